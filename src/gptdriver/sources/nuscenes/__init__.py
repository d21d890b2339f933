"""nuScenes key frames as Frames, through nuscenes-devkit (the optional ``[nuscenes]`` extra).

Nothing here imports the devkit at import time: it is loaded when a conversion starts.
"""

from gptdriver.sources.nuscenes.importer import (
    NuScenesImport,
    NuScenesImportConfig,
    import_nuscenes,
    load_nuscenes_frames,
    write_gptdriver_cache,
)

__all__ = ["NuScenesImport", "NuScenesImportConfig", "import_nuscenes", "load_nuscenes_frames", "write_gptdriver_cache"]

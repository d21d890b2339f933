"""Recorded traffic from CommonRoad scenario files (e.g. NGSIM US-101) as frames."""

from gptdriver.sources.commonroad.importer import (
    CommonRoadImport,
    CommonRoadImportConfig,
    import_commonroad,
    load_commonroad_frames,
)
from gptdriver.sources.commonroad.reader import RecordedScenario, read_scenario

__all__ = [
    "CommonRoadImport",
    "CommonRoadImportConfig",
    "RecordedScenario",
    "import_commonroad",
    "load_commonroad_frames",
    "read_scenario",
]

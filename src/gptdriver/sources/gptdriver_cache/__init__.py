"""GPT-Driver's cached nuScenes frames (``cached_nuscenes_info.pkl`` + ``split.json``).

:mod:`.convert` turns one cache entry into a Frame and back; :mod:`.importer` imports a whole cache
as a gptdriver dataset (``gptdriver import gptdriver-cache``).
"""

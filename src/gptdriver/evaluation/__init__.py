"""Open-loop evaluation in the conventions nuScenes planning papers publish.

* :mod:`.predictions`: prediction files (JSON lines; GPT-Driver's output pickle).
* :mod:`.metrics`: L2 and collision by horizon in the uniad / stp3 / any conventions.
* :mod:`.occupancy`: the BEV occupancy grid, cell-exact to VAD's reference.
* :mod:`.collision`: the object table, grid and exact (shapely) collision per waypoint.
* :mod:`.evaluate`: :func:`~gptdriver.evaluation.evaluate.evaluate_plans`, the one entry point.

Nothing is imported here, so reading a predictions file does not load shapely or the planners.
"""

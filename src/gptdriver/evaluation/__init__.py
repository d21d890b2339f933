"""Open-loop evaluation in the conventions nuScenes planning papers publish.

* :mod:`.metrics`: L2 and collision by horizon in the uniad / stp3 / any conventions.
* :mod:`.occupancy`: the BEV occupancy grid, cell-exact to VAD's reference.
* :mod:`.collision`: the object table, grid and exact (shapely) collision per waypoint.
* :mod:`.evaluate`: :func:`~gptdriver.evaluation.evaluate.evaluate_plans`, the one entry point.

The plans it scores are read from prediction files (:mod:`gptdriver.dataset.predictions`).
Nothing is imported here, so importing one module does not load shapely or the planners.
"""

"""gptdriver: motion planning as language modelling (GPT-Driver), end to end.

The package follows the way data flows:

    sources -> frames -> language -> planners -> evaluation -> reports

* ``sources``: turn logs (highway-env, NGSIM/CommonRoad, nuScenes, GPT-Driver's cache) into Frames.
* ``frames``: the one data model, its geometry and the object prediction models.
* ``dataset``: the on-disk dataset store (Parquet + manifest + splits).
* ``language``: prompts, chain-of-thought labels, parsing and fine-tuning files.
* ``planners``: one planner interface; baselines and the language-model planner.
* ``evaluation``: open-loop metrics in the published conventions.
* ``reports``: tables, charts and reasoning figures.
* ``closedloop``: driving a planner in highway-env.
"""

__version__ = "0.1.0"

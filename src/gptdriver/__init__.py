"""gptdriver: motion planning as language modelling (GPT-Driver), end to end.

The package follows the way data flows:

    sources -> frames -> language -> planners -> evaluation -> reports

* ``sources``: turn logs (highway-env, NGSIM/CommonRoad, nuScenes, GPT-Driver's cache) into Frames.
* ``frames``: the one data model (Frames, and the Plans planners answer with), its geometry and the
  object prediction models.
* ``dataset``: the files of the data flow: the dataset store (Parquet + manifest + splits) and the
  prediction files that hold a planner's plans.
* ``language``: prompts, chain-of-thought labels, parsing and fine-tuning files; the chat prompts
  and completions that text backends exchange.
* ``planners``: one planner interface; baselines and the language-model planner.
* ``evaluation``: open-loop metrics in the published conventions.
* ``reports``: tables, charts, reasoning figures and dataset summaries.
* ``closedloop``, ``serving``, ``experiments``: driving a planner in highway-env, serving one over
  HTTP, the paper's experiments.
* ``io``, ``safejson``, ``partials``, ``workers``, ``errors``: utilities every layer may use
  (atomic writes and safe pickles, bounded JSON, partial outputs, worker processes, errors).

A module imports only from the layers below its own; ``[tool.importlinter]`` in pyproject.toml
states the order and ``lint-imports`` checks it. The settings a user chooses travel as objects
named ``...Config`` (``TrainingConfig``, ``PromptConfig``, ``ClosedLoopConfig``).
"""

__version__ = "0.1.0"

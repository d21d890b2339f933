"""The paper's experiments, each resumable into an output directory.

* :mod:`.few_shot` (with :mod:`.few_shot_report`): Table 2, every planner trained on the same shares
  of the train scenes.
* :mod:`.icl` (with :mod:`.exemplars`): Table 3, in-context learning against fine-tuning.
* :mod:`.figures`: Fig. 4, reasoning figures of chosen or automatically picked frames.
* :mod:`.common`: settings records, per-cell result storage, names on disk.
"""

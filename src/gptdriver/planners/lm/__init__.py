"""The language-model planner: prompt encoder + text backend + parser + fallback.

* :mod:`.planner`: :class:`~.planner.LanguageModelPlanner`, behind the Planner interface.
* :mod:`.backend`: the TextBackend protocol every backend implements.
* Local models: :mod:`.local_backend` (embedded or Hugging Face models), :mod:`.decoding` (its
  settings, one DecodingConfig), :mod:`.generation` (batched decoding with a KV cache),
  :mod:`.constrained` (the trajectory's format automaton), :mod:`.templates` (chat prompts as
  token ids), :mod:`.tokenizer` and :mod:`.embedded` (the embedded model), :mod:`.training`
  (supervised fine-tuning), :mod:`.run` (run directories). :mod:`gptdriver.planners.spec` loads
  any model spec (``embedded``, a run, ``hf:``, ``openai:``).
* Remote models: :mod:`.openai_backend` (OpenAI and compatible servers).

Nothing here imports torch at package import; the modules that need it import it when used.
"""

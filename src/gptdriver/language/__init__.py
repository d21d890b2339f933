"""The language layer: frames as GPT-Driver's prompts and targets, and answers back as trajectories.

* ``prompts``: PromptConfig, PromptEncoder (system and user messages).
* ``reasoning``: the rule-made chain of thought (notable objects, effects) and the assistant message.
* ``meta_action``: the meta action of a human future (speed and behaviour).
* ``parser``: parse_output, a model's answer back to a (6, 2) trajectory, never raising.
* ``chat``: ChatExample, build_chat, chat_prompt (Observation -> ChatPrompt for planners).
* ``export``: fine-tuning JSONL for the OpenAI API or Hugging Face datasets.
* ``tokens``: the GPT tokenizer offline or a Hugging Face tokenizer, and how they cut prompts.
"""

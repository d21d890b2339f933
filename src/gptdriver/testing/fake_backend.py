"""A test double for :class:`~gptdriver.planners.lm.backend.TextBackend`: no model, a fixed answer.

:class:`FixedAnswerBackend` answers every prompt with the same valid GPT-Driver answer (a straight
trajectory at 5 m/s, with reasoning unless asked for the trajectory only), optionally taking time
like a model would, and records every prompt it was asked. Tests and benchmarks of the server and
the OpenAI client use it where the network and the protocol, not the model, are under test.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence

import numpy as np

from gptdriver.frames.types import FUTURE_STEPS, FUTURE_TIMES
from gptdriver.language.chat import ChatPrompt, Completion
from gptdriver.language.reasoning import TRAJECTORY_HEADER, trajectory_text

STRAIGHT_TRAJECTORY = np.column_stack(
    [np.zeros(FUTURE_STEPS), 5.0 * FUTURE_TIMES]
)  # (6, 2) ego frame, metres: straight ahead at 5 m/s
REASONING_TEXT = (
    "Thoughts:\n - Notable Objects from Perception: None\n   Potential Effects: None\n"
    "Meta Action: MOVE FORWARD WITH A CONSTANT SPEED\n"
)


class FixedAnswerBackend:
    """Answers every prompt with the same text. A test double, not a model.

    seconds_per_call: time one ``complete`` call takes (a batched model's fixed cost).
    seconds_per_prompt: extra time per prompt in the call.
    """

    def __init__(self, seconds_per_call: float = 0.0, seconds_per_prompt: float = 0.0, name: str = "fixed-answer"):
        self.name = name
        self.seconds_per_call = seconds_per_call
        self.seconds_per_prompt = seconds_per_prompt
        self.prompts: list[ChatPrompt] = []  # every prompt asked, in arrival order
        self.calls = 0
        self._lock = threading.Lock()

    @staticmethod
    def answer(reasoning: bool = True) -> str:
        trajectory = trajectory_text(STRAIGHT_TRAJECTORY)
        return REASONING_TEXT + TRAJECTORY_HEADER + "\n" + trajectory if reasoning else trajectory

    def complete(self, prompts: Sequence[ChatPrompt], *, reasoning: bool = True) -> list[Completion]:
        started = time.perf_counter()
        with self._lock:
            self.prompts.extend(prompts)
            self.calls += 1
        time.sleep(self.seconds_per_call + self.seconds_per_prompt * len(prompts))
        text = self.answer(reasoning)
        latency = (time.perf_counter() - started) / max(1, len(prompts))
        return [
            Completion(text, len(p.system.split()) + len(p.user.split()), len(text.split()), latency) for p in prompts
        ]

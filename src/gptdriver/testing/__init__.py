"""Small hand-built frames for tests, examples and docs. Pure numpy, no simulator needed."""

from gptdriver.testing.factory import make_frame, straight_history

__all__ = ["make_frame", "straight_history"]

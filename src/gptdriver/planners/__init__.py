"""Planners: one interface (``Planner.plan(observations) -> plans``), many implementations.

The plans they return are :class:`gptdriver.frames.plan.Plan` values.
"""

from gptdriver.planners.base import Planner

__all__ = ["Planner"]

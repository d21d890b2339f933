"""Planners: one interface (``Planner.plan(observations) -> plans``), many implementations."""

from gptdriver.planners.base import Plan, Planner

__all__ = ["Plan", "Planner"]

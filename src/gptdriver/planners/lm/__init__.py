"""The language-model planner: prompt encoder + text backend + parser + fallback."""

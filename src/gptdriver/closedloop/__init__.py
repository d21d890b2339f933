"""Closed-loop driving in highway-env: a planner drives, replanning every 0.5 s, and is scored.

* :mod:`~gptdriver.closedloop.controller`: pure pursuit + PID, from 6 waypoints to acceleration and
  steering for highway-env's ``ContinuousAction``.
* :mod:`~gptdriver.closedloop.episode`: :func:`run_episode`, one episode (scene and Observations
  from the highway data source, warm-up by its IDM driver, plan, track).
* :mod:`~gptdriver.closedloop.metrics`: collisions (DiLu's success rate), progress, speed, time to
  collision, jerk, lateral acceleration, off-road time.
* :mod:`~gptdriver.closedloop.runner`: :func:`run_closed_loop`, many episodes in parallel
  processes, resumable, with ``metrics.json`` and ``summary.md``; the ``gptdriver closed-loop``
  command.
* :mod:`~gptdriver.closedloop.render`: a GIF per episode, headless.
"""

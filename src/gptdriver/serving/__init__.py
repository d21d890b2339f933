"""Serving gptdriver's own language planners over HTTP (``gptdriver serve``).

``app`` builds the FastAPI server (OpenAI-compatible chat completions, ``/v1/plan``, ``/health``),
``batching`` merges concurrent requests into model batches, ``schemas`` holds the request and
response bodies, ``faults`` injects failures for testing clients, ``runs`` serves a run directory
and ``server`` runs uvicorn in the foreground or in a background thread.
"""

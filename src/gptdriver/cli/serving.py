"""Serving and driving: a language planner behind an OpenAI-compatible HTTP API, and any planner
driving closed-loop episodes in highway-env."""

from __future__ import annotations

from pathlib import Path

import typer

from gptdriver.cli.common import REFLECTION, SAMPLES, TEMPERATURE, config_from, console, err_console, warn
from gptdriver.planners.lm.decoding import DecodingConfig


def serve(
    model: str = typer.Option(
        ..., "--model", help="What to serve: a run directory made by 'gptdriver train', 'embedded' or hf:PATH."
    ),
    port: int = typer.Option(8000, "--port", min=0, max=65535, help="TCP port to listen on."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address to listen on; the default serves this machine only."),
    max_batch: int = typer.Option(8, "--max-batch", min=1, help="Most prompts the model answers in one batch."),
    batch_wait_ms: float = typer.Option(
        5.0, "--batch-wait-ms", min=0.0, help="How long a request waits for others to join its batch."
    ),
    faults: str | None = typer.Option(
        None,
        "--faults",
        envvar="GPTDRIVER_SERVE_FAULTS",
        hidden=True,
        help="Testing only: faults for the next requests, e.g. status:429:1,status:500,slow:5,malformed.",
    ),
    samples: int = SAMPLES,
    temperature: float = TEMPERATURE,
    seed: int = typer.Option(
        DecodingConfig.seed, "--seed", help="Seed of the sampled trajectories (with each prompt, so answers repeat)."
    ),
    reflection: bool = REFLECTION,
    api_key: str | None = typer.Option(
        None,
        "--api-key",
        envvar="GPTDRIVER_API_KEY",
        show_default=False,
        help="Require 'Authorization: Bearer KEY' on /v1/ requests (clients: OPENAI_API_KEY=KEY). Prefer the variable: "
        "a command line is visible to other users.",
    ),
) -> None:
    """Serve a language planner over HTTP: OpenAI-compatible /v1/chat/completions, /v1/plan, /health.

    Any OpenAI client can use the model through http://HOST:PORT/v1, gptdriver itself included:
    gptdriver plan --model openai:RUN-NAME --base-url http://127.0.0.1:8000/v1

    /v1/plan takes an observation as JSON and answers the planned trajectory; the API is described
    at http://HOST:PORT/docs. Stop with Ctrl+C.

    With --samples K every answer, chat or plan, carries the median of K sampled trajectories
    (as plan --samples does), at K times the trajectory's decoding cost; /health reports K.

    Unknown models get 404 model_not_found and prompts too long for the model 400
    context_length_exceeded, before any decoding; /docs states the limits on requests. Serving
    beyond this machine (--host 0.0.0.0) without --api-key is warned about.

    Example: gptdriver serve --model runs/embedded-sft --port 8000
    Example: gptdriver serve --model embedded --samples 8
    """
    decoding = config_from(DecodingConfig, locals())  # checked before the model loads
    from gptdriver.planners.spec import LOCAL_LANGUAGE_MODELS, parse_model_spec
    from gptdriver.serving.faults import FaultInjector
    from gptdriver.serving.runs import app_for_run
    from gptdriver.serving.server import is_loopback, listen
    from gptdriver.serving.server import serve as serve_app

    injector = FaultInjector.parse(faults) if faults else None
    listener = listen(host, port)
    if not api_key and not is_loopback(host):
        warn(
            f"serving on {host} without --api-key: anyone who can reach this machine can use the model; "
            "set GPTDRIVER_API_KEY to require a key"
        )
    try:
        parse_model_spec(model, LOCAL_LANGUAGE_MODELS)  # a bad spec fails before any loading
        console.print(f"loading {model}", highlight=False, soft_wrap=True)
        app_ = app_for_run(
            model,
            faults=injector,
            max_batch=max_batch,
            batch_wait_s=batch_wait_ms / 1000,
            decoding=decoding,
            api_key=api_key or None,
        )
        if injector is not None:
            err_console.print(f"[yellow]testing: injecting {injector.pending()} faults[/yellow]")
        bound = listener.getsockname()[1]
        console.print(f"serving {model} on http://{host}:{bound}/v1 (Ctrl+C stops)", highlight=False, soft_wrap=True)
        serve_app(app_, listener)
    finally:
        listener.close()


def closed_loop(
    planner: str = typer.Option(
        ...,
        "--planner",
        help="embedded (the packaged checkpoint), a language-model run (gptdriver train), hf:PATH, a saved "
        "planner directory (e.g. an ego-mlp from 'gptdriver baseline ego-mlp --save'), baseline:NAME "
        "(baseline:constant-velocity, baseline:constant-acceleration, "
        "baseline:lane-velocity) or idm (the IDM/MOBIL driver the data "
        "was made of, driving itself: the reference).",
    ),
    out: Path = typer.Option(..., "--out", help="Output directory; rerunning into it resumes the run."),
    env: str | None = typer.Option(None, "--env", help="highway, merge, roundabout or intersection."),
    episodes: int = typer.Option(
        10, "--episodes", help="Episodes to drive (episode i has the same scene in every run)."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the scenes; the same seed gives the same episodes."),
    duration: float | None = typer.Option(
        None, "--duration", help="Seconds the planner drives per episode (default 30)."
    ),
    lanes: int | None = typer.Option(None, "--lanes", help="Lanes of the main road (default: the data source's)."),
    density: float | None = typer.Option(
        None, "--density", help="highway-env vehicles_density (highway, intersection)."
    ),
    vehicles: int | None = typer.Option(None, "--vehicles", help="Traffic vehicles at the start."),
    preset: str | None = typer.Option(
        None, "--preset", help="dilu: DiLu's setting, highway-v0 with 4 lanes, density 2.0, 15 vehicles, 30 s."
    ),
    workers: int = typer.Option(1, "--workers", help="Episodes in parallel processes."),
    simulation_frequency: int = typer.Option(10, "--simulation-frequency", help="Hz the controller runs at (even)."),
    render_gif: bool = typer.Option(False, "--render-gif", help="Write a GIF per episode, with the plan drawn in."),
    route_steering: bool = typer.Option(
        False,
        "--route-steering",
        help="Where a plan stays in the route's lane, track the lane's centreline at the plan's progress "
        "instead of the plan's own path (docs/closed-loop.md). Off: the plan as it is.",
    ),
    prediction: str = typer.Option(
        "constant-deceleration",
        "--prediction",
        help="The objects' predicted futures the planner reads: constant-deceleration (a car that is slowing "
        "keeps slowing at its current rate until it stops), constant-turn-rate (that, and it keeps turning "
        "at its current yaw rate) or constant-velocity (as simulate writes them, and as runs drove before "
        "this option; docs/closed-loop.md).",
    ),
    reflection: bool = REFLECTION,
    samples: int = SAMPLES,
    temperature: float = TEMPERATURE,
) -> None:
    """Drive episodes in closed loop and score them: collisions (DiLu's success rate), progress,
    speed, time to collision, comfort and off-road time.

    Every 0.5 s the scene becomes an Observation (the same converter as simulate, after a 2 s
    warm-up driven by the IDM driver), the planner plans 6 waypoints (a failed plan falls back to
    constant velocity and is counted), and pure pursuit + PID track them through highway-env's
    ContinuousAction. Writes DIR/metrics.json, DIR/summary.md and per-episode plans (JSON lines).

    Example: gptdriver closed-loop --planner idm --preset dilu --episodes 20 --out runs/cl-idm
    """
    from gptdriver.closedloop.runner import ClosedLoopConfig, episode_config, run_closed_loop

    settings = ClosedLoopConfig(
        planner=planner,
        seed=seed,
        samples=samples,
        temperature=temperature,
        reflection=reflection,
        episode=episode_config(
            env,
            preset=preset,
            duration_s=duration,
            lanes=lanes,
            density=density,
            vehicles=vehicles,
            simulation_frequency=simulation_frequency,
            route_steering=route_steering,
            prediction=prediction,
        ),
    )
    report = run_closed_loop(settings, episodes, out, workers=workers, render_gif=render_gif)
    console.print(
        f"{planner} on {settings.episode.env}: success {report['success_rate']:.0%} over {report['episodes']} episodes "
        f"({report['collisions']} collisions), progress {report['mean_progress_m']:.0f} m, "
        f"speed {report['mean_speed']:.1f} m/s, plan failures {report['planner_failures']}; wrote {out / 'summary.md'}",
        highlight=False,
        soft_wrap=True,
    )

"""Run many closed-loop episodes of one planner: in parallel, resumable, summarised.

Layout of an output directory::

    DIR/run.json                      what was run (planner, env, traffic, duration); a rerun must match
    DIR/episodes/seed-000123.json     one finished episode's metrics (written last, atomically)
    DIR/episodes/seed-000123.jsonl    its per-plan records: plan, command, fallback, text, latency
    DIR/episodes/seed-000123.gif      its film, with --render-gif
    DIR/metrics.json                  totals over the episodes asked for, plus each episode
    DIR/summary.md                    the same as a Markdown report

Episode ``i`` of a run with seed ``S`` uses the scene seed of ``gptdriver simulate``
(:func:`~gptdriver.sources.highway.simulate.scene_seed`), so it is the same episode whatever the
number of episodes or workers. A rerun skips the episodes already stored and runs only the rest.
"""

from __future__ import annotations

import json
from concurrent.futures import as_completed
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from gptdriver import safejson
from gptdriver.closedloop.episode import EpisodeConfig, EpisodeResult, run_episode
from gptdriver.closedloop.metrics import EpisodeMetrics, aggregate_metrics
from gptdriver.errors import GptDriverError
from gptdriver.io import write_json_atomically, write_text_atomically
from gptdriver.partials import sweep_stale_partials_in
from gptdriver.planners.base import Planner
from gptdriver.planners.lm.decoding import DecodingConfig
from gptdriver.planners.spec import ModelSpec, load_spec_planner, parse_model_spec
from gptdriver.workers import process_pool

IDM_PLANNER = "idm"
RUN_FILE = "run.json"

# DiLu (Wen et al., 2024): highway-v0, 4 lanes, density 2.0, 15 vehicles, 30 s (30 decisions at 1 Hz).
PRESETS: dict[str, dict] = {
    "dilu": {"env": "highway", "lanes": 4, "density": 2.0, "vehicles": 15, "duration_s": 30.0},
}
# Published success rates in the DiLu setting, for the summary's comparison.
DILU_REFERENCE = {"DiLu (40 memories)": 0.70, "RL baseline (DiLu paper)": 0.69}


# --- planners -----------------------------------------------------------------------------------


# What --planner takes besides idm; openai: models answer too slowly to drive at 2 Hz.
PLANNER_KINDS = ("embedded", "run", "hf", "baseline", "saved")


def resolve_planner(spec: str, decoding: DecodingConfig | None = None) -> Planner | None:
    """The planner named by a ``--planner`` value; None for ``idm`` (the human driver drives).

    Every other value is a model spec (:mod:`gptdriver.planners.spec`): ``embedded``, a
    language-model run directory or ``hf:PATH`` load as the ``plan`` command loads them, decoding
    with ``decoding`` (default: greedy, one frame at a time); ``baseline:NAME`` is an analytic
    baseline; another directory is a saved planner (e.g. an ego-mlp saved by ``gptdriver baseline
    ... --save``).
    """
    parsed = check_planner_spec(spec, decoding)
    if parsed is None:
        return None
    if parsed.is_language_model:
        from transformers.utils import logging as hf_logging

        hf_logging.disable_progress_bar()  # one bar per worker would garble the episode bar
    return load_spec_planner(parsed, decoding or DecodingConfig(batch_size=1))


def check_planner_spec(spec: str, decoding: DecodingConfig | None = None) -> ModelSpec | None:
    """Fail fast, without loading any model, on a ``--planner`` value that cannot work (or on
    sampling asked of a planner that does not decode); the parsed spec, None for ``idm``."""
    if spec == IDM_PLANNER:
        parsed = None
    else:
        parsed = parse_model_spec(spec, PLANNER_KINDS)
    if decoding is not None and decoding.samples > 1 and not (parsed is not None and parsed.is_language_model):
        raise GptDriverError(f"--samples applies to language-model planners, not {spec}")
    return parsed


# --- settings -----------------------------------------------------------------------------------


def episode_config(
    env: str | None = None,
    *,
    preset: str | None = None,
    duration_s: float | None = None,
    lanes: int | None = None,
    density: float | None = None,
    vehicles: int | None = None,
    simulation_frequency: int = 10,
    route_steering: bool = False,
    prediction: str = EpisodeConfig.prediction,
) -> EpisodeConfig:
    """Episode settings from command-line choices: a preset's values, overridden by explicit ones."""
    if prediction == "noisy-gt":
        raise GptDriverError(
            "--prediction noisy-gt needs the logged future, which a live episode does not have; "
            "choose constant-deceleration, constant-turn-rate or constant-velocity"
        )
    values: dict = {}
    if preset is not None:
        if preset not in PRESETS:
            raise GptDriverError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
        values = dict(PRESETS[preset])
        if env is not None and env != values["env"]:
            raise GptDriverError(f"preset {preset} drives in {values['env']}, not {env}; drop --env or --preset")
    elif env is None:
        raise GptDriverError("say where to drive: --env highway|merge|roundabout|intersection, or --preset dilu")
    else:
        values["env"] = env
    explicit = {"duration_s": duration_s, "lanes": lanes, "density": density, "vehicles": vehicles}
    values.update({key: value for key, value in explicit.items() if value is not None})
    settings = EpisodeConfig(
        simulation_frequency=simulation_frequency, route_steering=route_steering, prediction=prediction, **values
    )
    if settings.duration_s <= 0:
        raise GptDriverError(f"--duration must be positive, got {settings.duration_s:g}")
    settings.simulation_config(seed=0)  # the data source checks env, lanes, density, vehicles, frequency, prediction
    return settings


# --- one run ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ClosedLoopConfig:
    """What a closed-loop run is; ``DIR/run.json`` holds it and a resumed run must match it."""

    planner: str
    episode: EpisodeConfig
    seed: int = 0
    samples: int = 1  # a language model plans with the median of this many sampled trajectories
    temperature: float = DecodingConfig.temperature
    reflection: bool = DecodingConfig.reflection  # a language model re-plans answers through predicted objects

    def decoding(self) -> DecodingConfig:
        """How a language model decodes here: one frame at a time, its samples seeded with the run's seed."""
        return DecodingConfig(
            batch_size=1, samples=self.samples, temperature=self.temperature, seed=self.seed, reflection=self.reflection
        )

    def to_json(self) -> dict:
        # Greedy decoding records nothing, so a run made before sampling existed still resumes.
        decoding = {"samples": self.samples, "temperature": self.temperature} if self.samples > 1 else {}
        # Reflection is recorded where it is on and the planner is a language model (it changes nothing
        # else): a run made before it existed planned without it, and resumes with --no-reflection.
        if self.reflection and self.planner != IDM_PLANNER:
            if parse_model_spec(self.planner, PLANNER_KINDS).is_language_model:
                decoding["reflection"] = True
        return {"planner": self.planner, "seed": self.seed, **decoding, **self.episode.to_json()}


def episode_seeds(seed: int, episodes: int) -> list[int]:
    from gptdriver.sources.highway.simulate import scene_seed

    return [scene_seed(seed, index) for index in range(episodes)]


def _episode_path(out: Path, seed: int, suffix: str) -> Path:
    return out / "episodes" / f"seed-{seed:010d}{suffix}"


def _store_episode(out: Path, result: EpisodeResult, simulation_frequency: int) -> None:
    seed = result.metrics.seed
    steps = "".join(json.dumps(record) + "\n" for record in result.steps)
    write_text_atomically(_episode_path(out, seed, ".jsonl"), steps)
    if result.film is not None:
        result.film.write_gif(_episode_path(out, seed, ".gif"), simulation_frequency)
    # The metrics file marks the episode done, so it is written last.
    record = {"ended": result.ended, **result.metrics.to_json()}
    write_json_atomically(_episode_path(out, seed, ".json"), record)


def _load_episode(out: Path, seed: int, need_gif: bool) -> tuple[EpisodeMetrics, str] | None:
    path = _episode_path(out, seed, ".json")
    if not path.is_file() or (need_gif and not _episode_path(out, seed, ".gif").is_file()):
        return None
    try:
        record = safejson.read(path, "episode record")
        ended = record.pop("ended")
        return EpisodeMetrics(**record), ended
    except (GptDriverError, AttributeError, TypeError, KeyError):
        return None  # a damaged record: run the episode again


def _check_run_file(out: Path, settings: ClosedLoopConfig) -> None:
    path = out / RUN_FILE
    wanted = settings.to_json()
    if path.is_file():
        stored = safejson.read(path, "run file (remove it or use another --out)")
        if not isinstance(stored, dict):
            raise GptDriverError(f"{path}: expected a JSON object; remove it or use another --out")
        if stored != wanted:
            changed = sorted(k for k in set(stored) | set(wanted) if stored.get(k) != wanted.get(k))
            raise GptDriverError(
                f"{out} holds a run with other settings ({', '.join(changed)} differ); "
                "use another --out to start a new run"
            )
    elif out.exists() and not out.is_dir():
        raise GptDriverError(f"{out} exists and is not a directory")
    else:
        write_json_atomically(path, wanted)


_worker_planner: Planner | None = None
_worker_error: GptDriverError | None = None


def _init_worker(settings: ClosedLoopConfig) -> None:
    # A user's mistake here must reach the parent as that error, not as a broken process pool.
    global _worker_planner, _worker_error
    try:
        _worker_planner = resolve_planner(settings.planner, settings.decoding())
    except GptDriverError as exc:
        _worker_error = exc


def _worker_episode(settings: ClosedLoopConfig, seed: int, out: Path, render: bool) -> tuple[EpisodeMetrics, str]:
    if _worker_error is not None:
        raise _worker_error
    result = run_episode(settings.episode, _worker_planner, seed, render=render)
    _store_episode(out, result, settings.episode.simulation_frequency)
    return result.metrics, result.ended


def run_closed_loop(
    settings: ClosedLoopConfig,
    episodes: int,
    out: str | Path,
    *,
    workers: int = 1,
    render_gif: bool = False,
    show_progress: bool = True,
    planner: Planner | None = None,
) -> dict:
    """Run (or finish) ``episodes`` episodes into ``out``; returns the totals written to metrics.json.

    ``planner`` may be given directly (library use, one process); otherwise ``settings.planner``
    is resolved in each worker process.
    """
    if episodes <= 0:
        raise GptDriverError(f"--episodes must be positive, got {episodes}")
    if workers <= 0:
        raise GptDriverError(f"--workers must be positive, got {workers}")
    if settings.seed < 0:
        raise GptDriverError(f"--seed must be >= 0, got {settings.seed}")
    decoding = settings.decoding()  # checks samples and temperature
    if planner is None:
        check_planner_spec(settings.planner, decoding)
    out = Path(out)
    sweep_stale_partials_in(out)
    _check_run_file(out, settings)

    seeds = episode_seeds(settings.seed, episodes)
    done: dict[int, tuple[EpisodeMetrics, str]] = {}
    for seed in seeds:
        stored = _load_episode(out, seed, render_gif)
        if stored is not None:
            done[seed] = stored
    todo = [seed for seed in seeds if seed not in done]
    workers = min(workers, max(len(todo), 1))

    columns = (
        TextColumn(f"closed loop {settings.planner} on {settings.episode.env}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("episodes, {task.fields[crashes]} collisions"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=Console(stderr=True), disable=not show_progress) as progress:
        task = progress.add_task("episodes", total=len(seeds), completed=len(done), crashes=0)

        def finished(seed: int, outcome: tuple[EpisodeMetrics, str]) -> None:
            done[seed] = outcome
            progress.update(task, advance=1, crashes=sum(m.collided for m, _ in done.values()))

        progress.update(task, crashes=sum(m.collided for m, _ in done.values()))
        if todo and workers == 1:
            global _worker_planner
            _worker_planner = planner if planner is not None else resolve_planner(settings.planner, decoding)
            for seed in todo:
                finished(seed, _worker_episode(settings, seed, out, render_gif))
        elif todo:
            # Fresh interpreters, so no highway-env class state or torch threads leak in.
            with process_pool(workers, initializer=_init_worker, initargs=(settings,)) as pool:
                futures = {pool.submit(_worker_episode, settings, seed, out, render_gif): seed for seed in todo}
                try:
                    for future in as_completed(futures):
                        finished(futures[future], future.result())
                except BaseException:
                    for future in futures:
                        future.cancel()
                    raise

    ordered = [done[seed] for seed in seeds]
    totals = aggregate_metrics([metrics for metrics, _ in ordered])
    ends: dict[str, int] = {}
    for _, ended in ordered:
        ends[ended] = ends.get(ended, 0) + 1
    report = {
        **totals,
        "episode_ends": dict(sorted(ends.items())),
        "settings": settings.to_json(),
        "per_episode": [
            {"episode": index, "ended": ended, **metrics.to_json()} for index, (metrics, ended) in enumerate(ordered)
        ],
    }
    write_json_atomically(out / "metrics.json", report)
    write_text_atomically(out / "summary.md", summary_markdown(report))
    return report


# --- reports ------------------------------------------------------------------------------------


def _fmt(value, digits: int = 2) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


COMPARISON_COLUMNS = (
    ("success_rate", "success"),
    ("collisions", "collisions"),
    ("mean_progress_m", "progress (m)"),
    ("mean_speed", "speed (m/s)"),
    ("episodes_ttc_below_2s", "TTC < 2 s"),
    ("mean_abs_jerk", "|jerk| (m/s³)"),
    ("mean_abs_lateral_acceleration", "|lat. acc.| (m/s²)"),
    ("total_off_road_s", "off-road (s)"),
    ("planner_failure_rate", "plan failures"),
)


def comparison_table(reports: dict[str, dict]) -> str:
    """A Markdown table of several runs' totals, one row per run (name -> metrics.json content)."""
    lines = [
        "| planner | episodes | " + " | ".join(title for _, title in COMPARISON_COLUMNS) + " |",
        "|---|---:|" + "---:|" * len(COMPARISON_COLUMNS),
    ]
    for name, report in reports.items():
        cells = [_fmt(report.get(key)) for key, _ in COMPARISON_COLUMNS]
        lines.append(f"| {name} | {report['episodes']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def summary_markdown(report: dict) -> str:
    """The run's Markdown summary: settings, totals, how to compare, and each episode."""
    settings = report["settings"]
    traffic = ", ".join(
        f"{key} {settings[key]}" for key in ("lanes", "density", "vehicles") if settings[key] is not None
    )
    lines = [
        f"# Closed loop: {settings['planner']} on {settings['env']}",
        "",
        f"{report['episodes']} episodes of {settings['duration_s']:g} s after a 2 s warm-up by the IDM driver, "
        f"seed {settings['seed']}, simulation at {settings['simulation_frequency']} Hz, replanning every 0.5 s"
        + (f"; {traffic}" if traffic else "")
        + ".",
        "",
        comparison_table({settings["planner"]: report}),
        f"Episode ends: {', '.join(f'{k} {v}' for k, v in report['episode_ends'].items())}. "
        f"Worst min TTC {_fmt(report['min_ttc_s'])} s, worst |jerk| {_fmt(report['max_abs_jerk'])} m/s³, "
        f"worst |lateral acceleration| {_fmt(report['max_abs_lateral_acceleration'])} m/s².",
        "",
    ]
    if (
        settings["env"] == "highway"
        and settings["lanes"] == 4
        and settings["density"] == 2.0
        and settings["vehicles"] == 15
    ):
        lines += [
            "DiLu setting (highway-v0, 4 lanes, density 2.0, 15 vehicles). Published success rates: "
            + ", ".join(f"{name} {rate:.0%}" for name, rate in DILU_REFERENCE.items())
            + ". The scenes here are the data source's (the ego starts inside the traffic, IDM/MOBIL "
            "traffic with spread target speeds), so compare against the IDM and baseline rows run here.",
            "",
        ]
    lines += [
        "Compare planners on the same episodes by rerunning with the same settings and seed, e.g. "
        "`--planner idm`, `--planner baseline:constant-velocity`, `--planner DIR` (a trained ego-mlp); "
        "`benchmarks/bench_closedloop.py` does this and prints one table.",
        "",
        "| episode | scene seed | ended | success | duration (s) | progress (m) | speed (m/s) | "
        "min TTC (s) | max |jerk| | "
        "max |lat. acc.| | off-road (s) | plans | failures |",
        "|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for episode in report["per_episode"]:
        lines.append(
            f"| {episode['episode']} | {episode['seed']} | {episode['ended']} | "
            f"{'yes' if episode['success'] else 'no'} | "
            f"{_fmt(episode['duration_s'], 1)} | {_fmt(episode['progress_m'], 1)} | {_fmt(episode['mean_speed'])} | "
            f"{_fmt(episode['min_ttc_s'])} | {_fmt(episode['max_abs_jerk'])} | "
            f"{_fmt(episode['max_abs_lateral_acceleration'])} | {_fmt(episode['off_road_s'], 1)} | "
            f"{episode['plans']} | {episode['planner_failures']} |"
        )
    return "\n".join(lines) + "\n"

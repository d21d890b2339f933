"""Fitting a run's proposal blend on its own train frames (``experiment proposal-blend``).

The run plans train frames as it would plan val: each frame's prompt shows its *out-of-fold*
proposal (:meth:`~gptdriver.planners.prompt_tools.PromptTools.build`, folds by scene, the run's
seed), so the answers trust the proposal as much as they would on unseen frames. The answers are
kept in ``OUT/answers.jsonl`` (resumable). Then every share in tenths is applied by the planner's own
blending step (self-reflection's ladder included), each frame is scored, and
:func:`~gptdriver.planners.lm.blend.fit_proposal_blend` keeps the best share overall and per meta
action. A 5-fold split by scene says whether the per-meta-action table beats one share on frames
it was not chosen on. Nothing here reads the val split.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from gptdriver.errors import GptDriverError
from gptdriver.evaluation.bootstrap import per_frame_averages
from gptdriver.evaluation.evaluate import evaluate_plans
from gptdriver.experiments.common import check_settings, progress_counter
from gptdriver.io import write_json_atomically
from gptdriver.planners.lm.blend import BLEND_FILE, SHARES, ProposalBlend, fit_proposal_blend
from gptdriver.planners.lm.decoding import DecodingConfig
from gptdriver.planners.proposal import PROPOSAL_FOLDS, scene_folds

ANSWERS_FILE = "answers.jsonl"
STUDY_FILE = "proposal_blend_study.json"


@dataclass(frozen=True)
class BlendStudy:
    """What the fit found. per_share: each share's (avg L2 m, collision %) on all the frames;
    fitted: the fit's own (L2, collision) there; folds_l2: (one share, the table) avg L2 on frames
    each was not chosen on (5 folds by scene); saved: where the blend was written."""

    blend: ProposalBlend
    frames: int
    per_share: dict[float, tuple[float, float]]
    fitted: tuple[float, float]
    folds_l2: tuple[float, float]
    saved: list[Path]


def fit_run_blend(
    model: str | Path,
    data: str | Path,
    out: str | Path,
    *,
    sample: int | None = None,
    min_frames: int = 30,
    decoding: DecodingConfig | None = None,
    into_run: bool = True,
    console=None,
) -> BlendStudy:
    """Fit the proposal blend of ``model`` (a run directory or ``embedded``) on ``sample`` frames
    spread over the train split of ``data`` (None: all of them), writing ``OUT/proposal_blend.json``
    and, with ``into_run`` and a run directory, the run's own copy, which ``plan`` then uses.
    console: a rich Console for the progress bar (None: none)."""
    from gptdriver.dataset import even_spread, load_dataset
    from gptdriver.planners.lm import run as runs
    from gptdriver.planners.planning import done_plans, plan_to_file
    from gptdriver.planners.prompt_tools import PromptTools
    from gptdriver.planners.spec import load_language_planner

    out = Path(out)
    decoding = replace(decoding or DecodingConfig(), proposal_blend=0.0)  # the answers alone; shares come after
    planner = load_language_planner(model, decoding)
    run_dir = planner.run_dir
    config = runs.read_run_config(run_dir)
    prompt_config = config.prompt_config(run_dir)
    if prompt_config.proposal is None:
        raise GptDriverError(f"{model}: the run reads no learned proposal (train --proposal); there is no blend to fit")
    train = load_dataset(data).split("train")
    if not train:
        raise GptDriverError(f"{data}: no train frames to fit the blend on")
    frames = even_spread(train, sample) if sample is not None else train
    settings = {"model": str(model), "data": str(data), "sample": sample, "decoding": repr(decoding)}
    check_settings(out, "proposal-blend", settings, lambda: (out / ANSWERS_FILE).exists())

    tools = PromptTools.build(prompt_config, train, seed=int(config.training.get("seed", 0)))
    planner.encoder = tools.encoder(prompt_config)
    planner.candidate_sources = tools.candidate_sources()
    answers_path = out / ANSWERS_FILE
    with progress_counter(console, "planning train frames", len(frames)) as advance:
        advance(len(done_plans(answers_path)) if answers_path.exists() else 0)
        plan_to_file(planner, frames, answers_path, batch_size=decoding.batch_size, on_batch=lambda p: advance(len(p)))
    answers = done_plans(answers_path)

    observations = planner.observations(frames)
    l2, collision = np.empty((len(frames), len(SHARES))), np.empty((len(frames), len(SHARES)))
    for column, share in enumerate(SHARES):
        blended = {
            frame.token: planner.blended(observation, answers[frame.token], share)
            for frame, observation in zip(frames, observations)
        }
        result = evaluate_plans(frames, blended)
        l2[:, column], collision[:, column] = per_frame_averages(result)
    meta_actions = [answers[frame.token].meta_action for frame in frames]
    blend = fit_proposal_blend(l2, meta_actions, min_frames)

    fitted = np.array([SHARES.index(blend.share_for(action)) for action in meta_actions])
    rows = np.arange(len(frames))
    study = BlendStudy(
        blend=blend,
        frames=len(frames),
        per_share={share: (float(l2[:, i].mean()), float(collision[:, i].mean())) for i, share in enumerate(SHARES)},
        fitted=(float(l2[rows, fitted].mean()), float(collision[rows, fitted].mean())),
        folds_l2=_folds_l2(l2, meta_actions, [frame.scene_id for frame in frames], min_frames),
        saved=[blend.save(out)],
    )
    if into_run and run_dir.resolve() != runs.packaged_embedded_dir().resolve():
        study.saved.append(blend.save(run_dir))  # the packaged checkpoint is not written from here
    write_json_atomically(out / STUDY_FILE, _study_record(study))
    return study


def _folds_l2(
    l2: np.ndarray, meta_actions: list[str | None], scenes: list[str], min_frames: int
) -> tuple[float, float]:
    """(one share, the table): avg L2 of each frame under a blend fitted on the other folds' scenes."""
    folds = scene_folds(scenes, min(PROPOSAL_FOLDS, max(2, len(set(scenes)))))  # a small sample may span few scenes
    one, table = np.empty(len(l2)), np.empty(len(l2))
    for fold in np.unique(folds):
        held, fit_on = folds == fold, folds != fold
        actions_fit = [action for action, keep in zip(meta_actions, fit_on) if keep]
        blends = (
            fit_proposal_blend(l2[fit_on], [None] * len(actions_fit), min_frames),
            fit_proposal_blend(l2[fit_on], actions_fit, min_frames),
        )
        for values, fitted in zip((one, table), blends):
            for row in np.flatnonzero(held):
                values[row] = l2[row, SHARES.index(fitted.share_for(meta_actions[row]))]
    return float(one.mean()), float(table.mean())


def _study_record(study: BlendStudy) -> dict:
    return {
        "frames": study.frames,
        "blend": study.blend.model_dump(),
        "per_share": {f"{share:.1f}": {"l2": l2, "collision": col} for share, (l2, col) in study.per_share.items()},
        "fitted": {"l2": study.fitted[0], "collision": study.fitted[1]},
        "held_out_folds_l2": {"one_share": study.folds_l2[0], "by_meta_action": study.folds_l2[1]},
        "blend_file": BLEND_FILE,
    }


def study_lines(study: BlendStudy) -> list[str]:
    """What the command prints: each share's score, the fit, and the held-out check."""
    lines = [f"{study.frames} train frames, each reading its out-of-fold proposal:"]
    for share, (l2, collision) in study.per_share.items():
        lines.append(f"  share {share:.1f}: avg L2 {l2:.3f} m, collision {collision:.3f} %")
    table = ", ".join(f"{action} {share:.1f}" for action, share in study.blend.by_meta_action.items()) or "none"
    lines.append(f"fitted: share {study.blend.share:.1f}; by meta action: {table}")
    lines.append(f"  the fit on these frames: avg L2 {study.fitted[0]:.3f} m, collision {study.fitted[1]:.3f} %")
    lines.append(
        f"  on held-out scenes ({PROPOSAL_FOLDS} folds): one share {study.folds_l2[0]:.3f} m, "
        f"by meta action {study.folds_l2[1]:.3f} m"
    )
    lines.append("wrote " + ", ".join(str(path) for path in study.saved))
    return lines

"""The language-model planner: prompt encoder + text backend + parser, behind the Planner interface.

Each Observation becomes GPT-Driver's system and user messages; the backend answers; the parser
reads the trajectory (and the reasoning) back. A frame whose answer does not parse keeps
``trajectory=None`` with the parser's (or the backend's) failure reason, so evaluation counts it
invalid and fills its declared fallback; closed-loop driving uses :meth:`fallback_trajectory`
(constant velocity) for it. Every Plan records the answer's text, token counts and latency.

With ``reflection`` (the default), each answer is checked against the objects' predicted futures
(:mod:`gptdriver.planners.reflection`). Where it collides, a chat model (``openai:``, ``hf:``) is
first asked again in a second turn that names the object and the time, and its revised answer is
taken if it is collision-free; otherwise the plan follows the collision-free candidate nearest to
the answer (what the decoder also wrote, constant velocity, the answer's path braked, the extra
``candidate_sources``), and keeps the answer when none is. ``Plan.reflection`` records what happened.

With ``proposal_blend`` (a run that reads a learned proposal), the plan is then mixed with the
proposal the prompt showed, at a share that may follow the answer's meta action
(:mod:`gptdriver.planners.lm.blend`): the model's errors and its tool's are partly independent, so
their weighted mean is closer than either (docs/models.md). With reflection on, where that mix
collides with a predicted object, the plan takes the nearest share whose path is clear. The plan's
text stays the model's answer.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from gptdriver.errors import GptDriverError
from gptdriver.frames.plan import TRANSPORT_FAILURE, Plan
from gptdriver.frames.types import Observation
from gptdriver.language.chat import PROMPT_TOO_LONG, ChatPrompt, Completion, chat_prompt
from gptdriver.language.ego_motion import constant_velocity_rollout
from gptdriver.language.parser import parse_output
from gptdriver.language.prompts import PromptEncoder
from gptdriver.planners.base import Planner
from gptdriver.planners.lm.backend import TextBackend
from gptdriver.planners.lm.blend import SHARES, ProposalBlend, mixed
from gptdriver.planners.reflection import (
    DEFAULT_EGO_MARGIN_M,
    PROPOSAL_SOURCE,
    CandidateSource,
    Hit,
    PredictedCollisions,
    analytic_candidates,
    follow_up_question,
    safest_candidate,
    source_candidates,
)

BACKEND_ERROR = TRANSPORT_FAILURE  # a resumed run retries these frames


class LanguageModelPlanner(Planner):
    """Plans by asking a language model.

    backend: any TextBackend (local model, OpenAI API, an OpenAI-compatible server).
    encoder: how observations become prompts (GPT-Driver's defaults when None).
    reasoning: ask for thoughts and a meta action before the trajectory.
    strict: accept only the exact target format (the parser's strict mode).
    reflection: check answers against the predicted objects and re-plan where they collide.
    reflection_margin_m: how far (m) the ego's box grows on every side in that check.
    reflection_lanes: check the objects' lane-following paths too, where a frame has a map.
    second_turn: ask a colliding answer again in a second chat turn; None: where the backend
        ``converses`` (chat models; a model trained here to plan answers one turn).
    candidate_sources: extra candidates for reflection, by name (e.g. a learned proposal, the
        experience memory): each ``(observation) -> (6, 2) or None``, called only where an answer collides.
    proposal_blend: the share of ``candidate_sources[PROPOSAL_SOURCE]`` in each valid plan: one
        share, or a :class:`~gptdriver.planners.lm.blend.ProposalBlend` by meta action (0: none).
    """

    name = "language-model"

    def __init__(
        self,
        backend: TextBackend,
        encoder: PromptEncoder | None = None,
        *,
        reasoning: bool = True,
        strict: bool = False,
        run_dir: Path | None = None,
        reflection: bool = True,
        reflection_margin_m: float = DEFAULT_EGO_MARGIN_M,
        reflection_lanes: bool = False,
        second_turn: bool | None = None,
        candidate_sources: Mapping[str, CandidateSource] | None = None,
        proposal_blend: ProposalBlend | float = 0.0,
    ):
        self.backend = backend
        self.encoder = encoder or PromptEncoder()
        self.reasoning = reasoning
        self.strict = strict
        self.run_dir = run_dir
        self.reflection = reflection
        self.reflection_margin_m = reflection_margin_m
        self.reflection_lanes = reflection_lanes
        self.second_turn = getattr(backend, "converses", False) if second_turn is None else second_turn
        self.candidate_sources = dict(candidate_sources or {})
        if proposal_blend and PROPOSAL_SOURCE not in self.candidate_sources:
            raise GptDriverError(
                f"a proposal blend of {proposal_blend} needs a model that reads a learned proposal (train --proposal)"
            )
        if not isinstance(proposal_blend, ProposalBlend):
            self.proposal_blend = ProposalBlend(share=proposal_blend) if proposal_blend else None
        else:
            self.proposal_blend = proposal_blend

    def plan(self, observations: Sequence[Observation]) -> list[Plan]:
        prompts = [chat_prompt(o, self.encoder, reasoning=self.reasoning) for o in observations]
        completions = self.backend.complete(prompts, reasoning=self.reasoning)
        plans = [self._plan_of(o, c) for o, c in zip(observations, completions, strict=True)]
        if self.reflection:
            plans = self._reflected(observations, prompts, completions, plans)
        if self.proposal_blend is not None:
            blend = self.proposal_blend
            plans = [self.blended(o, plan, blend.share_for(plan.meta_action)) for o, plan in zip(observations, plans)]
        return plans

    def _plan_of(self, observation: Observation, completion: Completion) -> Plan:
        common = dict(
            token=observation.token,
            text=completion.text,
            prompt_tokens=completion.prompt_tokens,
            completion_tokens=completion.completion_tokens,
            latency_s=completion.latency_s,
        )
        if completion.error is not None:
            # A prompt too long for the model is final; any other backend error is retried by a resumed run.
            final = completion.error.startswith(PROMPT_TOO_LONG)
            failure = completion.error if final else f"{BACKEND_ERROR}: {completion.error}"
            return Plan(trajectory=None, failure=failure, **common)
        parsed = parse_output(completion.text, strict=self.strict)
        return Plan(
            trajectory=parsed.trajectory,
            failure=parsed.failure,
            meta_action=parsed.meta_action,
            notable_objects=parsed.notable_objects,
            **common,
        )

    def blended(self, observation: Observation, plan: Plan, share: float) -> Plan:
        """``plan`` with ``share`` of the observation's proposal mixed in (after reflection, as
        :meth:`plan` does); a plan without a trajectory, or a frame without a proposal, stays as it is."""
        if plan.trajectory is None:
            return plan
        proposal = self.candidate_sources[PROPOSAL_SOURCE](observation)
        if proposal is None:
            return plan
        if not self.reflection:
            return replace(plan, trajectory=mixed(plan.trajectory, proposal, share))
        # Two paths that pass an object on either side can meet on it. Where the blend collides with
        # a predicted object, the plan takes the nearest share (in tenths) whose path is clear, and
        # keeps the answer where none is.
        check = self._check(observation)
        ladder = sorted((other for other in SHARES if other != share), key=lambda other: (abs(other - share), other))
        for nearest in (share, *ladder):
            candidate = mixed(plan.trajectory, proposal, nearest)
            if check.first_hit(candidate) is None:
                return replace(plan, trajectory=candidate)
        return plan

    def _check(self, observation: Observation) -> PredictedCollisions:
        return PredictedCollisions(observation, self.reflection_margin_m, lanes=self.reflection_lanes)

    def _reflected(
        self,
        observations: Sequence[Observation],
        prompts: list[ChatPrompt],
        completions: list[Completion],
        plans: list[Plan],
    ) -> list[Plan]:
        """The plans after self-reflection: those whose answer collides with a predicted object re-planned."""
        colliding: list[tuple[int, PredictedCollisions, Hit]] = []
        for index, (observation, plan) in enumerate(zip(observations, plans)):
            if plan.trajectory is None:
                continue
            check = self._check(observation)
            hit = check.first_hit(plan.trajectory)
            if hit is not None:
                colliding.append((index, check, hit))
        revised: list[Completion | None] = [None] * len(colliding)
        if self.second_turn and colliding:
            questions = [
                prompts[i].followed_up(completions[i].text, follow_up_question(observations[i], hit))
                for i, _, hit in colliding
            ]
            revised = list(self.backend.complete(questions, reasoning=self.reasoning))
        plans = list(plans)
        for (index, check, hit), second in zip(colliding, revised, strict=True):
            plans[index] = self._replanned(observations[index], plans[index], completions[index], check, hit, second)
        return plans

    def _replanned(
        self,
        observation: Observation,
        plan: Plan,
        completion: Completion,
        check: PredictedCollisions,
        hit: Hit,
        second: Completion | None,
    ) -> Plan:
        """The plan of a colliding answer: the second turn's answer where it parses and is
        collision-free, else the nearest collision-free candidate, else the candidate that meets the
        objects latest (:func:`~gptdriver.planners.reflection.safest_candidate`), else the answer."""
        answer = plan.trajectory
        candidates = list(completion.alternatives)
        if second is not None:
            # Both turns cost: the plan counts their tokens and time whichever answer it keeps.
            plan = replace(
                plan,
                prompt_tokens=(plan.prompt_tokens or 0) + second.prompt_tokens,
                completion_tokens=(plan.completion_tokens or 0) + second.completion_tokens,
                latency_s=(plan.latency_s or 0.0) + second.latency_s,
            )
            revised = self._plan_of(observation, second)
            if revised.trajectory is not None and check.first_hit(revised.trajectory) is None:
                return replace(
                    revised,
                    prompt_tokens=plan.prompt_tokens,
                    completion_tokens=plan.completion_tokens,
                    latency_s=plan.latency_s,
                    reflection=hit.reflection("second turn", first_answer=plan.text),
                )
            candidates += second.alternatives
        candidates += analytic_candidates(observation, answer)
        candidates += source_candidates(observation, self.candidate_sources)
        chosen = safest_candidate(answer, hit, candidates, check)
        if chosen is None:
            return replace(plan, reflection=hit.reflection(None))
        contact_s = None if chosen.hit is None else chosen.hit.time_s
        return replace(
            plan,
            trajectory=np.asarray(chosen.trajectory, dtype=np.float64),
            reflection=hit.reflection(chosen.label, contact_s=contact_s),
        )

    @staticmethod
    def fallback_trajectory(observation: Observation) -> np.ndarray:
        """(6, 2) constant velocity from the ego velocity vector (v * t), ego frame, metres: what
        closed-loop driving follows when a plan failed."""
        return constant_velocity_rollout(observation.ego)

"""The tools a language planner's prompt reads beyond the frame (Agent-Driver): the experience
memory (``--memory K``) and the learned proposal (``--proposal NAME``).

They are built from the train split when a run trains, saved in its run directory, and load with
it, so ``plan --model RUN`` reads the tools the model was trained with::

    RUN/memory.safetensors, RUN/memory.json   the experience memory (planners.memory)
    RUN/proposal/                             the proposal's planner, a saved baseline

The train frames' proposals are out of fold (:mod:`gptdriver.planners.proposal`); they serve the
training alone, so only the planner fitted on all the train frames is saved.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from gptdriver.errors import GptDriverError
from gptdriver.frames.types import Frame, Observation
from gptdriver.language.prompts import PromptConfig, PromptEncoder
from gptdriver.planners.memory import ExperienceMemory
from gptdriver.planners.proposal import ProposalTool
from gptdriver.planners.reflection import PROPOSAL_SOURCE, CandidateSource
from gptdriver.planners.registry import fit_baseline, load_planner, planner_spec

PROPOSAL_DIR = "proposal"


@dataclass
class PromptTools:
    """The memory and the proposal of one prompt configuration; None where the prompt has none."""

    memory: ExperienceMemory | None = None
    proposal: ProposalTool | None = None

    @classmethod
    def build(cls, config: PromptConfig, train_frames: Sequence[Frame], seed: int = 0) -> PromptTools:
        """The tools ``config`` asks for, built from ``train_frames`` (the proposal out of fold)."""
        memory = ExperienceMemory.build(train_frames) if config.memory_k else None
        proposal = None
        if config.proposal:
            if not planner_spec(config.proposal).trainable:
                raise GptDriverError(
                    f"--proposal {config.proposal}: a proposal is a learned baseline (e.g. ego-mlp, context-mlp); "
                    f"{config.proposal} learns nothing the prompt could not say itself"
                )
            proposal = ProposalTool.fit(train_frames, partial(fit_baseline, config.proposal, seed=seed), seed=seed)
        return cls(memory, proposal)

    @classmethod
    def load(
        cls, run_dir: str | Path, config: PromptConfig, memory_frames: Sequence[Frame] | None = None
    ) -> PromptTools:
        """The tools saved in a run directory; ``memory_frames`` rebuilds the memory from them instead."""
        run_dir = Path(run_dir)
        memory = None
        if config.memory_k:
            rebuilt = memory_frames is not None
            memory = ExperienceMemory.build(memory_frames) if rebuilt else ExperienceMemory.load(run_dir)
        proposal = ProposalTool(load_planner(run_dir / PROPOSAL_DIR)) if config.proposal else None
        return cls(memory, proposal)

    def save(self, run_dir: str | Path) -> None:
        run_dir = Path(run_dir)
        if self.memory is not None:
            self.memory.save(run_dir)
        if self.proposal is not None:
            self.proposal.planner.save_pretrained(run_dir / PROPOSAL_DIR)

    @classmethod
    def of_dataset(cls, config: PromptConfig, dataset, seed: int = 0) -> PromptTools:
        """The tools ``config`` asks for, built from ``dataset``'s train split (what the prompt
        inspection commands show; a frame of the train split gets its out-of-fold proposal)."""
        if not (config.memory_k or config.proposal):
            return cls()
        train_frames = dataset.split("train")
        if not train_frames:
            raise GptDriverError(
                f"{dataset.path}: the memory and the proposal learn from the train split, which is empty"
            )
        return cls.build(config, train_frames, seed)

    def candidate_sources(self) -> dict[str, CandidateSource]:
        """What the tools would drive, as self-reflection's extra candidates (planners.reflection):
        the proposal, and the future of the nearest experience in the memory."""
        sources: dict[str, CandidateSource] = {}
        if self.proposal is not None:
            sources[PROPOSAL_SOURCE] = self.proposal.proposal
        if self.memory is not None:
            memory = self.memory

            def nearest_experience(observation: Observation) -> np.ndarray | None:
                found = memory.experiences(observation, 1)
                return found[0][0] if found else None

            sources["memory"] = nearest_experience
        return sources

    def encoder(self, config: PromptConfig) -> PromptEncoder:
        """The prompt encoder of ``config``, reading these tools."""
        return PromptEncoder(
            config,
            experiences=self.memory.experiences if self.memory is not None else None,
            proposals=self.proposal.proposal if self.proposal is not None else None,
        )

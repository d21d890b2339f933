"""How a local language model decodes: one :class:`DecodingConfig`, the single source of the settings.

The ``plan`` command's decoding options are its fields (a test holds the two together), and the
config travels whole from the command line through
:func:`~gptdriver.planners.spec.load_language_planner` into
:class:`~gptdriver.planners.lm.local_backend.LocalBackend`. Errors name the field.
"""

from __future__ import annotations

from dataclasses import dataclass

from gptdriver.errors import GptDriverError
from gptdriver.planners.lm.generation import TrajectorySampling, sampling_for
from gptdriver.planners.reflection import DEFAULT_EGO_MARGIN_M

DEFAULT_MAX_NEW_TOKENS = 384  # free text (reasoning) per answer; the constrained trajectory comes on top
DTYPES = ("auto", "float32", "bfloat16")
# The proposal's share in the plan of a run that reads one, chosen on all 11,099 train frames of the
# corpus (out-of-fold proposals) for the shipped checkpoint: it scored best of the tenths 0.6 to 0.9 on
# L2 and collision both (docs/models.md).
DEFAULT_PROPOSAL_BLEND = 0.8
MAX_REFLECTION_MARGIN_M = 5.0  # wider, and a lane change passes no car in the next lane


@dataclass(frozen=True)
class DecodingConfig:
    """batch_size: prompts decoded together. On a CPU, 16 planned as fast as 8 and faster than 32 or
        64, with less memory than 32 (docs/speed.md); a GPU wants more.
    constrained: force the trajectory's format (every answer parses); False lets the model write
        freely until it ends its answer.
    max_new_tokens: the budget of free tokens (the reasoning) per answer.
    consistent_numbers: with constrained decoding, keep a number whose integer the model split
        between two neighbours (8 or 9) near their boundary (see :mod:`~gptdriver.planners.lm.constrained`).
    median_numbers: with greedy constrained decoding, write each part of a number (sign, integer,
        decimals) at the median of the model's belief over its values, not at its most likely token.
    weigh_meta_actions: with constrained decoding and reasoning, write the mean of the trajectories
        after each likely meta action, weighted by the model's belief (the text names the most likely
        one); False follows the greedy meta action alone; None weighs unless ``sample_reasoning``.
    samples, temperature: plan with the coordinate-wise median of this many trajectories sampled at
        this temperature (1: greedy decoding).
    sample_reasoning: with samples > 1, sample each answer's reasoning too, so samples may choose
        other meta actions (False: one greedy reasoning that every sample follows).
    seed: of the sampled trajectories (with each prompt's tokens, so batches do not matter).
    dtype: ``auto`` (bfloat16 where the hardware makes it fast, else float32), ``float32`` or ``bfloat16``.
    threads: torch CPU threads while decoding; None: one for small models (see
        :data:`~gptdriver.planners.lm.local_backend.SMALL_MODEL_PARAMETERS`), torch's setting for larger ones.
    reflection: check each answer against the objects' predicted futures and, where it collides,
        re-plan (:mod:`~gptdriver.planners.reflection`); False leaves the answers as decoded.
    reflection_margin_m: metres the ego's box grows on every side in that check (0: the
        evaluation's box; the default drives safer in closed loop and costs open-loop L2, docs/models.md).
    reflection_lanes: also check each object's lane-following paths where the frame has a map
        (:mod:`~gptdriver.frames.lane_prediction`); off: the frame's own predictions alone.
    proposal_blend: for a run that reads a learned proposal (``train --proposal``), its share in
        the plan: after self-reflection, the trajectory is (1 - share) x the answer + share x the
        proposal its prompt showed (see :mod:`~gptdriver.planners.lm.planner`). None: the shares
        by meta action the run saved (``experiment proposal-blend``), else
        :data:`DEFAULT_PROPOSAL_BLEND` for such a run, 0 for others; 0: the answer as decoded.
    """

    batch_size: int = 16
    constrained: bool = True
    max_new_tokens: int = DEFAULT_MAX_NEW_TOKENS
    consistent_numbers: bool = True
    median_numbers: bool = True
    weigh_meta_actions: bool | None = None
    samples: int = 1
    temperature: float = TrajectorySampling.temperature
    sample_reasoning: bool = False
    seed: int = 0
    dtype: str = "auto"
    threads: int | None = None
    reflection: bool = True
    reflection_margin_m: float = DEFAULT_EGO_MARGIN_M
    reflection_lanes: bool = False
    proposal_blend: float | None = None

    def __post_init__(self):
        for name in ("batch_size", "max_new_tokens", "samples"):
            if getattr(self, name) < 1:
                raise GptDriverError(f"decoding {name} must be at least 1, got {getattr(self, name)}")
        if self.threads is not None and self.threads < 1:
            raise GptDriverError(f"decoding threads must be at least 1, got {self.threads}")
        if not 0.0 <= self.reflection_margin_m <= MAX_REFLECTION_MARGIN_M:
            raise GptDriverError(
                f"decoding reflection_margin_m is metres from 0 to {MAX_REFLECTION_MARGIN_M:g}, "
                f"got {self.reflection_margin_m}"
            )
        if self.proposal_blend is not None and not 0.0 <= self.proposal_blend <= 1.0:
            raise GptDriverError(f"decoding proposal_blend is a share from 0 to 1, got {self.proposal_blend}")
        if self.dtype not in DTYPES:
            raise GptDriverError(f"unknown dtype {self.dtype!r} (decoding dtype); choose {', '.join(DTYPES)}")
        if self.sample_reasoning and self.samples == 1:
            raise GptDriverError("decoding sample_reasoning needs samples > 1 (--sample-reasoning needs --samples K)")
        sampling = self.sampling()  # checks the temperature
        if sampling is not None and not self.constrained:
            raise GptDriverError(
                "sampled trajectories need constrained decoding (decoding samples > 1, constrained off)"
            )
        if self.weigh_meta_actions and self.sample_reasoning:
            raise GptDriverError(
                "sampled reasoning and weighed meta actions both span the meta actions; choose one "
                "(decoding sample_reasoning or weigh_meta_actions)"
            )

    def sampling(self) -> TrajectorySampling | None:
        """The :class:`~gptdriver.planners.lm.generation.TrajectorySampling` of ``samples``; None: greedy."""
        return sampling_for(self.samples, self.temperature, self.seed, reasoning=self.sample_reasoning)

    @property
    def weighs_meta_actions(self) -> bool:
        """``weigh_meta_actions`` with its default filled in: weigh unless the reasoning is sampled."""
        return not self.sample_reasoning if self.weigh_meta_actions is None else self.weigh_meta_actions

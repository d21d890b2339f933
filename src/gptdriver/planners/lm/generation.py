"""Batched decoding with a KV cache, free text first, then (optionally) the constrained
trajectory, greedy or sampled.

One loop serves every case. Each row of the batch is in one of three modes:

* free: the model writes whatever it likes (the reasoning), greedy, until it writes the
  ``Trajectory:`` header; then the row turns constrained. Without a grammar, free rows stop at the
  end-of-sequence token.
* constrained: the :class:`~gptdriver.planners.lm.constrained.TrajectoryGrammar` decides. The
  model is called only at the format's choices (signs, digits); the tokens the format fixes are
  appended to the row's next input, so one model call consumes "chosen token + forced tokens".
  A free row that stops, or runs out of budget, before writing the header gets the header forced.
* done: the row leaves the batch (its cache rows are dropped), so long answers do not slow the
  others down.

Rows at different places of the format feed different numbers of tokens per call. Each call's
input is left-padded to the longest row's chunk; padding positions are masked out of the attention
and every row keeps its own position ids, so holes in the cache change nothing.

Prompts that share a prefix (the system message and the chat template's opening) reuse its KV
cache: it is computed once (:class:`PrefixCache`) and copied into each batch.

With :class:`TrajectorySampling`, a row that reaches its trajectory forks into ``samples`` rows
that share its reasoning and its KV cache (nothing is recomputed), and each samples its numbers.
The reasoning is written once, greedily. From a batch's first fork on, the cache as it stood is a
trunk that every fork attends to in place (:mod:`~gptdriver.planners.lm.shared_prefix`); the
cache rows then hold only what each row feeds after it.
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

from gptdriver.errors import GptDriverError
from gptdriver.language.reasoning import TRAJECTORY_HEADER
from gptdriver.planners.lm import meta_mixture, shared_prefix
from gptdriver.planners.lm.constrained import GrammarState, TrajectoryGrammar
from gptdriver.planners.lm.meta_mixture import ActionTree, MetaActionBelief

_FREE, _CONSTRAINED, _WAITING, _DONE = range(4)
_HEADER_TAIL_TOKENS = 8  # enough tokens to hold "Trajectory:" however it was cut
_SPARE_POSITIONS = 128  # room a KV buffer keeps for the tokens still to come
# Logits kept by a call that scores meta-action trees (rows x tree tokens x vocabulary; about
# 256 MB): with a large vocabulary, fewer trees are scored per call.
_SCORED_LOGITS = 1 << 26
# Greedy free text is decoded with prompt lookup: each row proposes the tokens that followed the
# last earlier occurrence of its latest tokens (in the prompt or its own answer; the thoughts copy
# the objects' descriptions), and one call checks them all. Up to this many a row, and this many
# in all per call, so a wide batch does not pay more for proposals than it saves.
_DRAFT_TOKENS = 8
_DRAFT_POSITIONS = 64
_DRAFT_NGRAM = 3


@dataclass
class DecodeStats:
    """What a decode cost: model calls (forward passes, prefill included), tokens fed through the
    model, tokens chosen by a model call (of which ``accepted_tokens`` had been proposed by prompt
    lookup and fed already, so they cost no call of their own) and tokens the format forced
    without one; and how many
    numbers consistent-number decoding kept to a window (see ``TrajectoryGrammar.split_window``),
    and how many answers weighed more than one meta action (see :mod:`~gptdriver.planners.lm.meta_mixture`)."""

    model_calls: int = 0
    fed_tokens: int = 0
    chosen_tokens: int = 0
    forced_tokens: int = 0
    windowed_numbers: int = 0
    weighed_answers: int = 0
    accepted_tokens: int = 0

    def add(self, other: DecodeStats) -> None:
        for name in (
            "model_calls",
            "fed_tokens",
            "chosen_tokens",
            "forced_tokens",
            "windowed_numbers",
            "weighed_answers",
            "accepted_tokens",
        ):
            setattr(self, name, getattr(self, name) + getattr(other, name))


@dataclass(frozen=True)
class TrajectorySampling:
    """Sample each prompt's trajectory ``samples`` times at ``temperature`` instead of greedily.

    seed: with the prompt's token ids, seeds each sample's own generator, so a prompt's samples
    are the same whatever batch it is decoded in.
    reasoning: sample the reasoning too, so each sample may pick another meta action; False keeps
    one greedy reasoning that every sampled trajectory follows.
    """

    samples: int = 1
    temperature: float = 0.6  # the best of those measured for the median of 8 (docs/models.md)
    seed: int = 0
    reasoning: bool = False

    def __post_init__(self):
        if self.samples < 1:
            raise GptDriverError(f"samples must be at least 1, got {self.samples}")
        if not self.temperature > 0:
            raise GptDriverError(f"temperature must be positive, got {self.temperature}")

    def generator(self, prompt: list[int], sample: int):
        import torch

        # hash() of a tuple of ints is the same in every process (only str and bytes are salted).
        seed = hash((self.seed, sample, tuple(prompt))) & 0xFFFF_FFFF_FFFF_FFFF
        return torch.Generator().manual_seed(seed)


def sampling_for(
    samples: int, temperature: float = TrajectorySampling.temperature, seed: int = 0, reasoning: bool = False
):
    """What ``--samples K`` means: None (greedy decoding) for K = 1, else a
    :class:`TrajectorySampling`. The settings are checked either way."""
    sampling = TrajectorySampling(samples, temperature, seed, reasoning)
    return sampling if samples > 1 else None


@dataclass
class _Row:
    prompt: int = 0  # index of the prompt this row answers
    sample: int = 0
    generated: list[int] = field(default_factory=list)
    pending: list[int] = field(default_factory=list)  # tokens to feed at the next call
    length: int = 0  # real tokens in the cache: the next position id
    mode: int = _FREE
    state: GrammarState | None = None
    free_tokens: int = 0
    generator: object | None = None  # torch.Generator of a sampled trajectory; None: greedy
    forked: bool = False
    window: tuple[float, float] | None = None  # values the number at ``window_slot`` must keep to
    window_slot: int = -1
    seed_ids: list[int] = field(default_factory=list)  # the token ids that seed its samples
    branch: int = 0  # weighed answers: which likely meta action the row follows
    tree: ActionTree | None = None  # weighed answers: the meta-action tree the next call scores
    draft: list[int] = field(default_factory=list)  # proposed tokens at the end of ``pending``
    lookup: dict = field(default_factory=dict)  # n-gram -> where it last began in seed_ids + generated
    looked_up: int = 0  # positions of seed_ids + generated entered in ``lookup``


def new_cache(model):
    """A KV cache for ``model`` whose full-attention layers append in place (see :func:`_growing_layer`);
    other layers (sliding windows) stay transformers' own."""
    from transformers import DynamicCache, DynamicLayer

    cache = DynamicCache(config=model.config)
    cache.layers = [_growing_layer() if type(layer) is DynamicLayer else layer for layer in cache.layers]
    return cache


def _growing_layer():
    return _growing_layer_class()()


@functools.cache
def _growing_layer_class():
    """A DynamicLayer whose keys and values live in a buffer with spare room.

    ``DynamicLayer`` concatenates at every call, copying the whole cache each time: with a batch of
    32 long prompts that was a quarter of the decoding time. Here a call writes its few new
    positions into the buffer (growing it by a fixed margin when full: a copy every 128 positions,
    not every call) and the layer exposes views of the filled part.

    It subclasses transformers' ``DynamicLayer`` (exported by ``transformers``, documented with the
    cache classes but not a stable extension point): it overrides what a layer does to its tensors
    (``update``, ``get_seq_length``, ``batch_repeat_interleave``, ``batch_select_indices``, ``crop``).
    pyproject.toml pins the range it ran on; tests/test_lm_cache.py checks that it decodes exactly
    as ``DynamicLayer`` does.

    After a batch's first fork (:mod:`~gptdriver.planners.lm.shared_prefix`) the layer holds only
    the positions fed since: ``offset`` counts the trunk's positions before them.
    """
    from transformers import DynamicLayer

    class GrowingLayer(DynamicLayer):
        def lazy_initialization(self, key_states, value_states):
            super().lazy_initialization(key_states, value_states)
            self.length = 0
            self.offset = 0
            self.buffers = None

        def restart(self, offset: int) -> None:
            """Hold nothing from here on; the ``offset`` positions before live in a trunk."""
            self.length, self.offset, self.buffers = 0, offset, None

        def update(self, key_states, value_states, *args, **kwargs):
            if not self.is_initialized:
                self.lazy_initialization(key_states, value_states)
            new = key_states.shape[-2]
            if self.buffers is None or self.length + new > self.buffers[0].shape[-2]:
                self._reserve(self.length + new + _SPARE_POSITIONS, key_states, value_states)
            keys, values = self.buffers
            keys[:, :, self.length : self.length + new] = key_states
            values[:, :, self.length : self.length + new] = value_states
            self.length += new
            self._expose()
            return self.keys, self.values

        def _reserve(self, capacity, key_states, value_states):
            shape = list(key_states.shape)
            shape[-2] = capacity
            keys = key_states.new_empty(shape)
            values = value_states.new_empty(shape[:-1] + [value_states.shape[-1]])
            if self.buffers is not None and self.length:
                keys[:, :, : self.length] = self.buffers[0][:, :, : self.length]
                values[:, :, : self.length] = self.buffers[1][:, :, : self.length]
            self.buffers = (keys, values)

        def _expose(self):
            self.keys = self.buffers[0][:, :, : self.length]
            self.values = self.buffers[1][:, :, : self.length]

        def get_seq_length(self) -> int:
            return self.offset + self.length if self.is_initialized else 0

        def batch_repeat_interleave(self, repeats: int) -> None:
            if self.buffers is not None:
                self.buffers = tuple(b.repeat_interleave(repeats, dim=0) for b in self.buffers)
                self._expose()

        def batch_select_indices(self, indices) -> None:
            if self.buffers is not None:
                self.buffers = tuple(b[indices] for b in self.buffers)
                self._expose()

        def crop(self, tokens_to_remove: int) -> None:
            if tokens_to_remove < 0 and self.length > 0:
                self.length = max(0, self.length + tokens_to_remove)
                self._expose()

    return GrowingLayer


class PrefixCache:
    """The KV cache of one shared prompt prefix (batch of one), kept between calls."""

    def __init__(self):
        self._ids: tuple[int, ...] | None = None
        self._cache = None

    def get(self, model, ids: list[int], rows: int):
        """A fresh cache of ``rows`` copies of the prefix ``ids``, computed on first use."""
        import torch

        if self._ids != tuple(ids):
            cache = new_cache(model)
            model(input_ids=torch.tensor([ids], device=model.device), cache=cache, use_cache=True, logits_to_keep=1)
            self._ids, self._cache = tuple(ids), cache
        copied = copy.copy(self._cache)
        copied.layers = [copy.copy(layer) for layer in self._cache.layers]
        for layer in copied.layers:
            layer.batch_repeat_interleave(rows)  # new tensors: the kept prefix stays as it is
        return copied


@dataclass
class WeighedAnswer:
    """One prompt's answer decoded with weighed meta actions (see
    :mod:`~gptdriver.planners.lm.meta_mixture`).

    thoughts: the free tokens written, through the one that completed ``Meta Action:``.
    belief: the model's belief over every meta action after them.
    branches: per likely meta action, best first: its text, its renormalised weight and its
        samples' trajectory tokens (one sample when greedy).
    """

    thoughts: list[int]
    belief: MetaActionBelief
    branches: list[tuple[str, float, list[list[int]]]]


@dataclass(frozen=True)
class MetaActionWeighing:
    """Decode weighed meta actions: after the greedy thoughts, score every meta action and decode
    a trajectory after each likely one (:meth:`~gptdriver.planners.lm.meta_mixture.MetaActionBelief.likely`)."""

    min_weight: float = meta_mixture.MIN_WEIGHT
    max_actions: int = meta_mixture.MAX_ACTIONS


def decode(
    model,
    tokenizer,
    prompts: list[list[int]],
    *,
    grammar: TrajectoryGrammar | None,
    reasoning: bool,
    max_new_tokens: int,
    prefix: list[int] | None = None,
    prefix_cache: PrefixCache | None = None,
    sampling: TrajectorySampling | None = None,
    consistent_numbers: bool = True,
    median_numbers: bool = True,
    stop_texts: tuple[str, ...] = (),
    weighing: MetaActionWeighing | None = None,
    proposals: Sequence[Sequence[int]] = (),
) -> tuple[list, DecodeStats]:
    """Answers (token ids, the end-of-sequence token left out) for a batch of prompts: greedy, or
    with ``sampling`` ``samples`` answers per prompt (prompt by prompt, in order) that share their
    greedy reasoning and differ in their sampled trajectories (with ``sampling.reasoning``, they
    fork after the prompt and sample the reasoning too). Sampling needs a grammar.

    grammar: constrain the trajectory (None: free text until end-of-sequence).
    reasoning: let the model write free text before the trajectory (only matters with a grammar;
        without reasoning the answer starts with the trajectory list).
    max_new_tokens: the budget of free tokens per row.
    prefix: token ids every prompt starts with, whose cache ``prefix_cache`` holds.
    consistent_numbers: keep a number whose integer the model split between two neighbours to the
        values near their boundary (see :mod:`gptdriver.planners.lm.constrained`).
    median_numbers: greedy rows choose each part of a number at the median of the model's belief
        over its values, not at its most likely token (see :mod:`gptdriver.planners.lm.constrained`).
    stop_texts: without a grammar, a row also ends once its text holds one of these (the answer
        may run a few characters past it, within the token that completed it).
    weighing: with a grammar and reasoning, a row that writes ``Meta Action:`` is scored on every
        meta action in one forward pass over its cache, and forks into a trajectory after each
        likely one; its entry in the answers is then a :class:`WeighedAnswer` instead of token ids.
        Rows that never write a meta action are decoded as without it.
    proposals: token sequences (typical answers) that prompt lookup may copy from too, where the
        row's own prompt and answer hold no earlier occurrence of its latest tokens.
    """
    import torch

    if weighing is not None and (grammar is None or not reasoning or (sampling is not None and sampling.reasoning)):
        raise GptDriverError("weighed meta actions need constrained decoding with greedy reasoning")
    with torch.inference_mode(), shared_prefix.attending(model):
        return _decode(
            model,
            tokenizer,
            prompts,
            grammar,
            reasoning,
            max_new_tokens,
            prefix,
            prefix_cache,
            sampling,
            consistent_numbers,
            median_numbers,
            stop_texts,
            weighing,
            _ngram_index(proposals),
        )


def _decode(
    model,
    tokenizer,
    prompts,
    grammar,
    reasoning,
    max_new_tokens,
    prefix,
    prefix_cache,
    sampling,
    consistent_numbers,
    median_numbers,
    stop_texts,
    weighing,
    typical,
):
    import torch

    if sampling is not None and grammar is None:
        raise GptDriverError("sampled trajectories need constrained decoding")
    if stop_texts and grammar is not None:
        raise GptDriverError(
            "stop texts end free-text decoding; with a grammar the trajectory header ends the free text"
        )
    stats = DecodeStats()
    stop_ids = _stop_ids(model, tokenizer)
    # Role and padding tokens never belong inside an answer.
    banned = torch.tensor(sorted(set(tokenizer.all_special_ids) - stop_ids), dtype=torch.long)
    rows = [_Row(prompt=i, seed_ids=ids) for i, ids in enumerate(prompts)]
    if grammar is not None and not reasoning:
        for row in rows:
            forced, row.state = grammar.forced(grammar.start())
            row.mode, row.generated = _CONSTRAINED, list(forced)
            stats.forced_tokens += len(forced)
    start = len(prefix) if prefix else 0
    for row, ids in zip(rows, prompts):
        row.pending = list(ids[start:]) + row.generated
        row.length = start
    cache = prefix_cache.get(model, prefix, len(rows)) if prefix else new_cache(model)
    # From the batch's first fork on, the cache before it is a trunk that the forks share.
    shares_trunk, trunk = shared_prefix.supported(model, cache), None
    device = model.device
    mask = torch.ones((len(rows), start), dtype=torch.long, device=device)
    active = list(range(len(rows)))
    pad_id = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else 0
    weighed: dict[int, WeighedAnswer] = {}  # per prompt whose meta actions were weighed
    stop_texts = (meta_mixture.META_LINE,) if weighing is not None else stop_texts
    vocabulary = model.get_output_embeddings().weight.shape[0]

    while True:
        trees = _plant_trees(rows, active, prompts, mask, tokenizer, vocabulary) if weighing is not None else {}
        batch_rows = [rows[r] for r in active]
        chunk_ids, chunk_mask, positions = _chunk(batch_rows, pad_id, device)
        # A call that scores trees keeps the logits of every tree node; its mask says which
        # earlier tokens each node sees (its own branch), the others' are causal as usual.
        keep_logits = max(
            [len(row.pending) for row in batch_rows if row.tree is not None]
            + [1 + len(row.draft) for row in batch_rows],
            default=1,
        )
        attention = _chunk_attention(batch_rows, mask, chunk_mask) if trees or trunk is not None else None
        mask = torch.cat([mask, chunk_mask], dim=1)
        logits = (
            model(
                input_ids=chunk_ids,
                attention_mask=mask if attention is None else attention,
                position_ids=positions,
                cache=cache,
                use_cache=True,
                logits_to_keep=keep_logits,
                **({} if trunk is None else {"trunk": trunk}),
            )
            .logits.float()
            .cpu()
        )
        width = chunk_ids.shape[1]
        all_logits, logits = logits, logits[:, -1, :]
        logits[:, banned] = -float("inf")
        stats.model_calls += 1
        stats.fed_tokens += int(chunk_mask.sum())
        keep, still_active, hidden = (
            [],
            [],
            [],
        )  # per surviving row: its batch position, its index, cache columns it must not see
        draft_tokens = min(_DRAFT_TOKENS, _DRAFT_POSITIONS // len(active))
        for j, r in enumerate(active):
            row = rows[r]
            row.length += len(row.pending)
            if row.tree is not None:
                group, hide = _weigh(
                    rows, r, all_logits[j], width, mask.shape[1] - width, weighing, grammar, weighed, stats
                )
            elif row.mode in (_WAITING, _DONE):  # riding along: fed nothing
                group, hide = [r], [[]]
            elif row.mode == _FREE and row.generator is None and not (sampling is not None and sampling.reasoning):
                group = [r]
                checked = all_logits[j, all_logits.shape[1] - 1 - len(row.draft) :]
                hide = [
                    _greedy_free_steps(
                        row,
                        checked,
                        banned,
                        mask.shape[1],
                        grammar,
                        tokenizer,
                        stop_ids,
                        max_new_tokens,
                        stats,
                        stop_texts,
                        weighing,
                    )
                ]
                if row.mode == _FREE:
                    row.draft = _proposal(row, draft_tokens, typical)
                    row.pending = row.pending + row.draft
            elif row.mode == _FREE:  # sampled reasoning: every member of a fork has its generator
                fork = sampling is not None and sampling.reasoning and not row.forked
                group = _fork(rows, r, sampling) if fork else [r]
                hide = [[]] * len(group)
                for member in group:
                    token = _sample(logits[j], rows[member], sampling)
                    _free_step(
                        rows[member], token, grammar, tokenizer, stop_ids, max_new_tokens, stats, stop_texts, weighing
                    )
            else:
                group = _fork(rows, r, sampling) if sampling and not row.forked else [r]
                hide = [[]] * len(group)
                for member in group:
                    _constrained_step(
                        rows[member], logits[j], grammar, stats, sampling, consistent_numbers, median_numbers
                    )
            for member, columns in zip(group, hide):
                keep.append(j)
                still_active.append(member)
                hidden.append(columns)
        finished = [i for i, r in enumerate(still_active) if rows[r].mode == _DONE]
        if len(finished) == len(still_active):
            break
        # Dropping rows copies the whole cache; a finished row that rides along costs a row of
        # attention per call. So finished rows leave only once they are a quarter of the batch.
        if 4 * len(finished) >= len(still_active):
            gone = set(finished)
            keep = [j for i, j in enumerate(keep) if i not in gone]
            still_active = [r for i, r in enumerate(still_active) if i not in gone]
            hidden = [columns for i, columns in enumerate(hidden) if i not in gone]
        if keep != list(range(len(active))):
            index = torch.tensor(keep, dtype=torch.long, device=device)
            if trunk is None and shares_trunk and len(set(keep)) < len(keep):
                trunk = shared_prefix.freeze(cache, index)
            else:
                cache.batch_select_indices(index)  # drops finished rows, copies forked ones (no trunk)
                if trunk is not None:
                    trunk.select(index)
            mask = mask[index]
        for i, columns in enumerate(hidden):
            if columns:
                mask[i, columns] = 0
        active = still_active
    rows.sort(key=lambda row: (row.prompt, row.branch, row.sample))
    if weighing is None:
        return [row.generated for row in rows], stats
    answers: list = []
    for prompt in range(len(prompts)):
        own = [row for row in rows if row.prompt == prompt]
        if prompt not in weighed:
            answers.append([row.generated for row in own])
            continue
        answer = weighed[prompt]
        answer.branches = [
            (action, weight, [row.generated for row in own if row.branch == branch])
            for branch, (action, weight, _) in enumerate(answer.branches)
        ]
        answers.append(answer)
    return answers, stats


def _plant_trees(rows: list[_Row], active: list[int], prompts, mask, tokenizer, vocabulary: int) -> dict[int, object]:
    """Give the rows waiting to be weighed their meta-action trees, once no row writes free text
    any more (so one call scores them all), as many as the logits budget allows. Each tree's row
    drops the cached tokens its tree does not share (where the tokens the model wrote differ from
    the answer's own tokenization) and feeds the tree as its next chunk."""
    if any(rows[r].mode == _FREE for r in active):
        return {}
    trees = {}
    for j, r in enumerate(active):
        row = rows[r]
        if row.mode != _WAITING:
            continue
        head = meta_mixture.answer_head(tokenizer.decode(row.generated, skip_special_tokens=True))
        tree = meta_mixture.action_tree(tokenizer, prompts[row.prompt], head)
        cached = list(prompts[row.prompt]) + row.generated[:-1]  # the last token written was never fed
        reused = min(
            tree.start - 1, next((i for i, (a, b) in enumerate(zip(cached, tree.sequences[0])) if a != b), len(cached))
        )
        width = tree.start - reused + len(tree.tokens)
        if trees and (len(trees) + 1) * width * vocabulary > _SCORED_LOGITS:
            break  # the rest are scored in the next call
        # The cache holds the row's real tokens in position order: keep the first ``reused``.
        real = mask[j].cumsum(0)
        mask[j] = mask[j] * (real <= reused)
        row.length = reused
        row.pending = list(tree.sequences[0][reused : tree.start]) + tree.tokens.tolist()
        row.tree = tree
        trees[r] = tree
    return trees


def _chunk_attention(rows: list[_Row], mask, chunk_mask):
    """(rows, 1, width, cached + width) boolean attention of a call in which some rows feed
    meta-action trees, or whose cache has a trunk: every token sees the row's cached tokens and,
    within the chunk, itself and its ancestors (the tokens before it for a plain chunk; the shared
    part and its branch for a tree)."""
    import torch

    batch, width = chunk_mask.shape
    causal = torch.ones((width, width), dtype=torch.bool).tril()
    within = causal & chunk_mask.bool().cpu()[:, None, :]
    for i, row in enumerate(rows):
        n = len(row.pending)
        if row.tree is not None:
            tree, shared = row.tree, n - len(row.tree.tokens)
            sees = torch.zeros((n, n), dtype=torch.bool)
            sees[:, :shared] = causal[:n, :shared]
            sees[shared:, :shared] = True
            for node, parent in enumerate(tree.parents.tolist()):
                at = shared + node
                sees[at, shared:] = sees[shared + parent, shared:] if parent >= 0 else False
                sees[at, at] = True
            within[i, width - n :, width - n :] = sees
    diagonal = torch.arange(width)
    within[:, diagonal, diagonal] = True  # padding sees itself: no query attends to nothing
    cached = mask.bool()[:, None, :].expand(batch, width, mask.shape[1]).cpu()
    return torch.cat([cached, within], dim=2)[:, None].to(mask.device)


def _weigh(rows, r, logits, width, cached, weighing, grammar, weighed, stats) -> tuple[list[int], list[list[int]]]:
    """Read row ``r``'s meta-action belief off its tree's logits (kept for the chunk's last
    columns), record it, and turn the row into one constrained row per likely meta action (appended
    to ``rows``, ``r`` first), each right after its action's ``Trajectory:``. Returns their indices
    and, per fork, the cache columns (of the others' branches) it must not see."""
    row, tree = rows[r], rows[r].tree
    log_probabilities = logits.log_softmax(-1).numpy()
    nodes = len(tree.tokens)
    kept = log_probabilities.shape[0]
    belief = tree.belief(log_probabilities[kept - nodes - 1], log_probabilities[kept - nodes :])
    likely = belief.likely(weighing.min_weight, weighing.max_actions)
    stats.weighed_answers += len(likely) > 1
    weighed[row.prompt] = WeighedAnswer(thoughts=row.generated, belief=belief, branches=[(a, w, []) for a, w in likely])
    first_node = cached + width - nodes  # the cache column of the tree's first node
    group, hide = [], []
    for branch, (action, _) in enumerate(likely):
        a = tree.actions.index(action)
        fork = row if branch == 0 else replace(row, generated=[], pending=[])
        fork.tree, fork.branch = None, branch
        forced, fork.state = grammar.forced(grammar.start())
        fork.generated = list(forced)
        fork.pending = grammar.newline_ids + forced
        fork.length = len(tree.sequences[a])
        fork.seed_ids = list(tree.sequences[a]) + grammar.newline_ids
        fork.mode = _CONSTRAINED
        stats.forced_tokens += len(forced)
        if branch:
            rows.append(fork)
        group.append(r if branch == 0 else len(rows) - 1)
        hide.append([first_node + n for n in range(nodes) if not tree.paths[a, n]])
    return group, hide


def _fork(rows: list[_Row], r: int, sampling: TrajectorySampling) -> list[int]:
    """Split row ``r``, about to choose its first sampled token (the trajectory's first number, or
    with ``sampling.reasoning`` the answer's first token), into ``sampling.samples`` rows (appended
    to ``rows``), each with its own generator. Returns their indices, ``r`` first."""
    row = rows[r]
    prompt = row.seed_ids
    row.forked, row.generator = True, sampling.generator(prompt, 0)
    group = [r]
    for sample in range(1, sampling.samples):
        clone = copy.deepcopy(replace(row, generator=None))
        clone.sample, clone.generator = sample, sampling.generator(prompt, sample)
        rows.append(clone)
        group.append(len(rows) - 1)
    return group


def _sample(scores, row: _Row, sampling: TrajectorySampling) -> int:
    """Draw an index of ``scores`` (logits) at the sampling temperature, with the row's generator."""
    import torch

    probabilities = torch.softmax(scores / sampling.temperature, dim=-1)
    return int(torch.multinomial(probabilities, 1, generator=row.generator))


def _stop_ids(model, tokenizer) -> set[int]:
    ids = {tokenizer.eos_token_id}
    configured = getattr(getattr(model, "generation_config", None), "eos_token_id", None)
    if isinstance(configured, int):
        ids.add(configured)
    elif configured:
        ids.update(configured)
    return {i for i in ids if i is not None}


def _chunk(rows: list[_Row], pad_id: int, device):
    """Left-padded input ids, their attention mask and per-row position ids for one call."""
    import torch

    width = max(len(row.pending) for row in rows)
    ids = torch.full((len(rows), width), pad_id, dtype=torch.long)
    mask = torch.zeros((len(rows), width), dtype=torch.long)
    positions = torch.zeros((len(rows), width), dtype=torch.long)
    for i, row in enumerate(rows):
        n = len(row.pending)
        ids[i, width - n :] = torch.tensor(row.pending, dtype=torch.long)
        mask[i, width - n :] = 1
        positions[i, :] = row.length
        positions[i, width - n :] = torch.arange(row.length, row.length + n)
        if row.tree is not None:  # a tree's nodes sit at their depth after the shared part
            positions[i, width - len(row.tree.tokens) :] = torch.from_numpy(row.tree.start + row.tree.depths)
    return ids.to(device), mask.to(device), positions.to(device)


def _free_step(
    row: _Row,
    token: int,
    grammar,
    tokenizer,
    stop_ids,
    max_new_tokens: int,
    stats: DecodeStats,
    stop_texts: tuple[str, ...],
    weighing,
) -> None:
    stats.chosen_tokens += 1
    if token in stop_ids or row.free_tokens >= max_new_tokens:
        if grammar is None:
            row.mode = _DONE
            return
        # The model stopped (or ran out of budget) before the trajectory: write the header for it.
        text = tokenizer.decode(row.generated[-_HEADER_TAIL_TOKENS:])
        header = ([] if not row.generated or text.endswith("\n") else grammar.newline_ids) + grammar.header_ids
        _enter_grammar(row, header, grammar, stats)
        return
    row.generated.append(token)
    row.free_tokens += 1
    row.pending = [token]
    # Every token holds at least a character, so a stop text lies within its length in tokens.
    if any(stop in tokenizer.decode(row.generated[-len(stop) - 1 :]) for stop in stop_texts):
        # Weighed: the row waits for its meta actions to be scored (its last token is fed with them).
        row.mode, row.pending = (_WAITING, []) if weighing is not None else (_DONE, row.pending)
        return
    if grammar is not None and tokenizer.decode(row.generated[-_HEADER_TAIL_TOKENS:]).endswith(TRAJECTORY_HEADER):
        row.pending = []
        _enter_grammar(row, grammar.newline_ids, grammar, stats, first=[token])


def _greedy_free_steps(
    row: _Row, checked, banned, columns: int, grammar, tokenizer, stop_ids, max_new_tokens, stats, stop_texts, weighing
) -> list[int]:
    """Greedy free text after a call that fed the row its last token and ``row.draft``:
    ``checked`` (1 + len(draft), V) holds the logits after each of them. The model's choice after
    the last token is written; while it is the proposed token that was fed next, that token's
    cache entry stands and the model's choice after it is written too. Returns the cache columns
    (of the ``columns`` the cache now has) of the proposals that were not taken, which the row must
    no longer see."""

    draft, row.draft = row.draft, []
    scores = checked.clone()
    scores[:, banned] = -float("inf")
    predicted = scores.argmax(dim=-1).tolist()
    kept = 0
    while True:
        token = predicted[kept]
        _free_step(row, token, grammar, tokenizer, stop_ids, max_new_tokens, stats, stop_texts, weighing)
        if row.mode != _FREE or kept == len(draft) or token != draft[kept]:
            break  # this token was not fed (a proposal that ended the free text counts as not fed)
        kept += 1
        stats.accepted_tokens += 1
    rejected = len(draft) - kept
    row.length -= rejected
    return list(range(columns - rejected, columns))


def _proposal(row: _Row, tokens: int, typical: dict) -> list[int]:
    """Prompt lookup: up to ``tokens`` tokens that followed the latest earlier occurrence of the
    row's last ``_DRAFT_NGRAM`` (or fewer) tokens, in its prompt and its answer so far, else in the
    typical answers (``typical``: :func:`_ngram_index` of them)."""
    if tokens < 1:
        return []
    sequence = row.seed_ids + row.generated
    # Index the n-grams that now have a token after them (all but those ending at the last position).
    for end in range(max(row.looked_up, 1), len(sequence)):
        for n in range(1, _DRAFT_NGRAM + 1):
            if end - n >= 0:
                row.lookup[tuple(sequence[end - n : end])] = end - n
    row.looked_up = len(sequence)
    for n in range(_DRAFT_NGRAM, 0, -1):
        tail = tuple(sequence[-n:])
        if tail in row.lookup:
            start = row.lookup[tail]
            return sequence[start + n : start + n + tokens]
        if tail in typical:
            source, start = typical[tail]
            return list(source[start + n : start + n + tokens])
    return []


def _ngram_index(sequences: Sequence[Sequence[int]]) -> dict:
    """n-gram (up to ``_DRAFT_NGRAM`` tokens) -> (a sequence, where the n-gram begins in it), for
    the n-grams followed by a token; the first occurrence wins."""
    index: dict = {}
    for sequence in sequences:
        sequence = tuple(sequence)
        for end in range(1, len(sequence)):
            for n in range(1, min(_DRAFT_NGRAM, end) + 1):
                index.setdefault(sequence[end - n : end], (sequence, end - n))
    return index


def _enter_grammar(row: _Row, header: list[int], grammar: TrajectoryGrammar, stats, first: list[int] = ()) -> None:
    forced, row.state = grammar.forced(grammar.start())
    row.generated += header + forced
    row.pending = list(first) + header + forced
    row.mode = _CONSTRAINED
    stats.forced_tokens += len(header) + len(forced)


def _constrained_step(
    row: _Row, logits, grammar: TrajectoryGrammar, stats: DecodeStats, sampling, consistent: bool, median: bool
) -> None:
    import torch

    window = row.window if row.window_slot == row.state.slot else None
    allowed = grammar.allowed(row.state, window)
    scores = logits[allowed]
    probabilities = torch.softmax(scores, dim=-1)
    if row.generator is not None:
        choice = _sample(scores, row, sampling)
    else:
        choice = grammar.median_choice(row.state, allowed, probabilities) if median else None
        choice = int(scores.argmax()) if choice is None else choice
    token = int(allowed[choice])
    stats.chosen_tokens += 1
    if consistent:
        split = grammar.split_window(row.state, allowed, probabilities, token)
        if split is not None:
            if window is None:
                stats.windowed_numbers += 1
            else:  # a finer split within the same number narrows its window
                low, high = max(window[0], split[0]), min(window[1], split[1])
                split = (low, high) if low <= high else window
            row.window, row.window_slot = split, row.state.slot
    forced, row.state = grammar.forced(grammar.advance(row.state, token))
    row.generated += [token, *forced]
    row.pending = [token, *forced]
    stats.forced_tokens += len(forced)
    if grammar.done(row.state):
        row.mode = _DONE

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
that share its reasoning and its KV cache rows (the cache rows are copied, not recomputed), and
each samples its numbers. The reasoning is written once, greedily.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace

from gptdriver.errors import GptDriverError
from gptdriver.language.reasoning import TRAJECTORY_HEADER
from gptdriver.planners.lm.constrained import GrammarState, TrajectoryGrammar

_FREE, _CONSTRAINED, _DONE = range(3)
_HEADER_TAIL_TOKENS = 8  # enough tokens to hold "Trajectory:" however it was cut
_SPARE_POSITIONS = 128  # room a KV buffer keeps for the tokens still to come


@dataclass
class DecodeStats:
    """What a decode cost: model calls (forward passes, prefill included), tokens fed through the
    model, tokens chosen by a model call and tokens the format forced without one; and how many
    numbers consistent-number decoding kept to a window (see ``TrajectoryGrammar.split_window``),
    and how many answers weighed more than one meta action (see :mod:`~gptdriver.planners.lm.meta_mixture`)."""

    model_calls: int = 0
    fed_tokens: int = 0
    chosen_tokens: int = 0
    forced_tokens: int = 0
    windowed_numbers: int = 0
    weighed_answers: int = 0

    def add(self, other: "DecodeStats") -> None:
        for name in ("model_calls", "fed_tokens", "chosen_tokens", "forced_tokens", "windowed_numbers", "weighed_answers"):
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
    temperature: float = 0.6  # stage-3 checkpoint, median of 8: 1.40 m avg L2 at 0.6, 1.47 m at 1.0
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


def sampling_for(samples: int, temperature: float = TrajectorySampling.temperature, seed: int = 0, reasoning: bool = False):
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


def new_cache(model):
    """A KV cache for ``model`` whose full-attention layers append in place (see :func:`_growing_layer`)."""
    from transformers import DynamicCache
    from transformers.cache_utils import DynamicLayer

    cache = DynamicCache(config=model.config)
    cache.layers = [_growing_layer() if type(layer) is DynamicLayer else layer for layer in cache.layers]
    return cache


def _growing_layer():
    """A DynamicLayer whose keys and values live in a buffer with spare room.

    ``DynamicLayer`` concatenates at every call, copying the whole cache each time: with a batch of
    32 long prompts that was a quarter of the decoding time. Here a call writes its few new
    positions into the buffer (growing it by a fixed margin when full: a copy every 128 positions,
    not every call) and the layer exposes views of the filled part.
    """
    from transformers.cache_utils import DynamicLayer

    class GrowingLayer(DynamicLayer):
        def lazy_initialization(self, key_states, value_states):
            super().lazy_initialization(key_states, value_states)
            self.length = 0
            self.buffers = None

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
            return self.length if self.is_initialized else 0

        def batch_repeat_interleave(self, repeats: int) -> None:
            if self.get_seq_length() > 0:
                self.buffers = tuple(b.repeat_interleave(repeats, dim=0) for b in self.buffers)
                self._expose()

        def batch_select_indices(self, indices) -> None:
            if self.get_seq_length() > 0:
                self.buffers = tuple(b[indices] for b in self.buffers)
                self._expose()

        def crop(self, tokens_to_remove: int) -> None:
            if tokens_to_remove < 0 and self.get_seq_length() > 0:
                self.length = max(0, self.length + tokens_to_remove)
                self._expose()

    return GrowingLayer()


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
) -> tuple[list[list[int]], DecodeStats]:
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
    """
    import torch

    with torch.inference_mode():
        return _decode(
            model, tokenizer, prompts, grammar, reasoning, max_new_tokens, prefix, prefix_cache, sampling,
            consistent_numbers, median_numbers, stop_texts,
        )


def _decode(
    model, tokenizer, prompts, grammar, reasoning, max_new_tokens, prefix, prefix_cache, sampling, consistent_numbers, median_numbers,
    stop_texts,
):
    import torch

    if sampling is not None and grammar is None:
        raise GptDriverError("sampled trajectories need constrained decoding")
    if stop_texts and grammar is not None:
        raise GptDriverError("stop texts end free-text decoding; with a grammar the trajectory header ends the free text")
    stats = DecodeStats()
    stop_ids = _stop_ids(model, tokenizer)
    # Role and padding tokens never belong inside an answer.
    banned = torch.tensor(sorted(set(tokenizer.all_special_ids) - stop_ids), dtype=torch.long)
    rows = [_Row(prompt=i) for i in range(len(prompts))]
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
    device = model.device
    mask = torch.ones((len(rows), start), dtype=torch.long, device=device)
    active = list(range(len(rows)))
    pad_id = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else 0

    while True:
        chunk_ids, chunk_mask, positions = _chunk([rows[r] for r in active], pad_id, device)
        mask = torch.cat([mask, chunk_mask], dim=1)
        logits = model(
            input_ids=chunk_ids,
            attention_mask=mask,
            position_ids=positions,
            cache=cache,
            use_cache=True,
            logits_to_keep=1,
        ).logits[:, -1, :].float().cpu()
        logits[:, banned] = -float("inf")
        stats.model_calls += 1
        stats.fed_tokens += int(chunk_mask.sum())
        greedy = logits.argmax(dim=-1).tolist()
        keep, still_active = [], []  # per surviving row: its batch position (repeated for forks), its index
        for j, r in enumerate(active):
            row = rows[r]
            row.length += len(row.pending)
            if row.mode == _FREE:
                fork = sampling is not None and sampling.reasoning and not row.forked
                group = _fork(rows, r, prompts[row.prompt], sampling) if fork else [r]
                for member in group:
                    token = greedy[j] if rows[member].generator is None else _sample(logits[j], rows[member], sampling)
                    _free_step(rows[member], token, grammar, tokenizer, stop_ids, max_new_tokens, stats, stop_texts)
            else:
                group = _fork(rows, r, prompts[row.prompt], sampling) if sampling and not row.forked else [r]
                for member in group:
                    _constrained_step(rows[member], logits[j], grammar, stats, sampling, consistent_numbers, median_numbers)
            for member in group:
                if rows[member].mode != _DONE:
                    keep.append(j)
                    still_active.append(member)
        if not keep:
            break
        if keep != list(range(len(active))):
            index = torch.tensor(keep, dtype=torch.long, device=device)
            cache.batch_select_indices(index)  # drops finished rows, copies forked ones
            mask = mask[index]
        active = still_active
    rows.sort(key=lambda row: (row.prompt, row.sample))
    return [row.generated for row in rows], stats


def _fork(rows: list[_Row], r: int, prompt: list[int], sampling: TrajectorySampling) -> list[int]:
    """Split row ``r``, about to choose its first sampled token (the trajectory's first number, or
    with ``sampling.reasoning`` the answer's first token), into ``sampling.samples`` rows (appended
    to ``rows``), each with its own generator. Returns their indices, ``r`` first."""
    row = rows[r]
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
    return ids.to(device), mask.to(device), positions.to(device)


def _free_step(
    row: _Row, token: int, grammar, tokenizer, stop_ids, max_new_tokens: int, stats: DecodeStats, stop_texts: tuple[str, ...] = ()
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
        row.mode = _DONE
        return
    if grammar is not None and tokenizer.decode(row.generated[-_HEADER_TAIL_TOKENS:]).endswith(TRAJECTORY_HEADER):
        row.pending = []
        _enter_grammar(row, grammar.newline_ids, grammar, stats, first=[token])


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

"""Forked rows attend to the cache they forked from in place (cascade attention).

When a row forks (a weighed meta action's branches, a sampled trajectory's samples), each fork
needs the keys and values of everything before the fork: the prompt and the thoughts, hundreds of
positions. Copying them into every fork's cache rows made the forks most of the decoder's peak
memory and of the trajectories' attention time. Instead, at a batch's first fork the cache as it
stands becomes the :class:`Trunk`, one row per row of the batch then, and is never copied; the
cache rows start empty and hold only what each row feeds from then on. A query attends to the
trunk row it continues and to its own row, in two parts whose softmax statistics are merged::

    out = (e1 * o1 + e2 * o2) / (e1 * l1 + e2 * l2),  e_i = exp(m_i - max(m1, m2))

where each part ``i`` has the scores' maximum ``m_i``, the sum ``l_i`` of their exponentials
(after subtracting ``m_i``) and their weighted values ``o_i`` (as FlashAttention and cascade
inference compute it). Queries of the forks of one trunk row are stacked into one matrix product
against that row's keys, so the trunk is read once per call, not once per fork.

The sums run in another order than one softmax over the concatenated keys does, so the output
differs from it in the last float bits (tests/test_lm_shared_prefix.py bounds the difference);
the decoded answers can differ where the model's belief sits on a tie.

It serves Llama models (the embedded model, ``hf:`` Llamas) whose every cache layer is a
full-attention :func:`~gptdriver.planners.lm.generation.new_cache` layer and that run
transformers' SDPA attention; other models copy the forks' rows.
The attention function is registered with transformers' ``AttentionInterface`` and reads the
trunk from the ``trunk`` keyword that the model passes down to each layer's attention.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field

ATTENTION = "gptdriver_shared_prefix"
# The model families tests/test_lm_shared_prefix.py checks against copied rows (the embedded model
# is a Llama); other families copy their forks' rows.
TRUNK_MODEL_TYPES = ("llama",)


@dataclass
class Trunk:
    """The frozen cache of a batch at its first fork.

    keys, values: per layer, (trunk rows, key-value heads, length, head dim).
    parent: (rows,) long: the trunk row each row of the batch continues.
    """

    keys: list
    values: list
    parent: object
    _groups: tuple | None = field(default=None, repr=False)  # groups() of the current parent

    @property
    def length(self) -> int:
        """Cache columns the trunk holds: the first ``length`` columns of every row's mask."""
        return int(self.keys[0].shape[-2])

    def select(self, index) -> None:
        """Rows ``index`` (a long tensor) of the batch go on, in that order (as the cache's rows)."""
        self.parent = self.parent[index]
        self._groups = None

    def groups(self):
        """(slot, forks): each row's place among the rows of its trunk row, and the most rows a
        trunk row has (the stacked queries' width)."""
        import torch

        if self._groups is None:
            order = torch.argsort(self.parent, stable=True)
            parents = self.parent[order]
            starts = torch.searchsorted(parents, parents, right=False)
            slot = torch.empty_like(self.parent)
            slot[order] = torch.arange(len(order)) - starts
            self._groups = (slot, int(slot.max()) + 1 if len(slot) else 1)
        return self._groups


def supported(model, cache) -> bool:
    """Whether forks of this model's batch can share their trunk (see the module docstring): a
    model family whose attention layers are known to hand the ``trunk`` keyword to the attention
    function (a layer that dropped it would attend to its own rows alone), attending through
    :func:`attention`, and every cache layer able to restart (the growing layer of
    :func:`~gptdriver.planners.lm.generation.new_cache`; sliding-window layers cannot)."""
    return (
        getattr(model.config, "model_type", None) in TRUNK_MODEL_TYPES
        and model.config._attn_implementation == ATTENTION
        and all(callable(getattr(layer, "restart", None)) for layer in cache.layers)
    )


def freeze(cache, index) -> Trunk:
    """Turn ``cache`` (a batch about to be reordered by ``index``, which repeats the rows that
    fork) into a trunk; the cache's rows restart empty, one per entry of ``index``."""
    keys, values = [], []
    for layer in cache.layers:
        keys.append(layer.keys)
        values.append(layer.values)
        layer.restart(offset=layer.get_seq_length())
    return Trunk(keys=keys, values=values, parent=index.clone())


@contextmanager
def attending(model):
    """Within the block, a model that runs SDPA attention runs :func:`attention` (the same as
    SDPA where no trunk is given); the model's setting is restored after, so nothing saved with
    it names this attention."""
    before = getattr(model.config, "_attn_implementation", None)
    if before != "sdpa":
        yield
        return
    from transformers import AttentionInterface, AttentionMaskInterface
    from transformers.masking_utils import sdpa_mask

    if ATTENTION not in AttentionInterface._global_mapping:
        AttentionInterface.register(ATTENTION, attention)
        AttentionMaskInterface.register(ATTENTION, sdpa_mask)
    model.config._attn_implementation = ATTENTION
    try:
        yield
    finally:
        model.config._attn_implementation = before


def attention(module, query, key, value, attention_mask, dropout: float = 0.0, scaling=None, trunk=None, **kwargs):
    """transformers' attention-function signature: (batch, heads, queries, head dim) queries;
    ``key``/``value`` the layer's cache rows; ``attention_mask`` (batch, 1, queries, trunk + rows)
    boolean where ``trunk`` is given. Returns ((batch, queries, heads, head dim), None)."""
    from transformers.integrations.sdpa_attention import sdpa_attention_forward

    if trunk is None:
        return sdpa_attention_forward(
            module, query, key, value, attention_mask, dropout=dropout, scaling=scaling, **kwargs
        )
    import torch

    scale = scaling if scaling is not None else query.shape[-1] ** -0.5
    dtype = query.dtype
    query = query.float()
    batch, heads, queries, dim = query.shape
    kv_heads = key.shape[1]
    group = heads // kv_heads
    length = trunk.length
    layer = module.layer_idx
    visible = attention_mask.bool()

    # The trunk part: the queries of each trunk row's forks side by side, (trunk rows, kv heads,
    # group x forks x queries, dim), so grouped-query heads share their key head too.
    slot, forks = trunk.groups()
    rows = trunk.keys[layer].shape[0]
    stacked = query.new_zeros((rows, forks, heads, queries, dim))
    stacked[trunk.parent, slot] = query
    stacked = stacked.permute(0, 2, 1, 3, 4).reshape(rows, kv_heads, group * forks * queries, dim)
    sees = visible.new_zeros((rows, forks, queries, length))
    sees[trunk.parent, slot] = visible[:, 0, :, :length]
    sees = sees.reshape(rows, 1, 1, forks * queries, length).expand(rows, 1, group, forks * queries, length)
    sees = sees.reshape(rows, 1, group * forks * queries, length)
    scores = (stacked @ trunk.keys[layer].float().transpose(-1, -2)) * scale
    high, total, weighted = _softmax_parts(scores.masked_fill(~sees, -float("inf")), trunk.values[layer].float())

    def unstack(part):  # (trunk rows, kv heads, group x forks x queries, ...) -> (batch, heads, queries, ...)
        tail = part.shape[3:]
        part = part.reshape(rows, heads, forks, queries, *tail).transpose(1, 2)
        return part[trunk.parent, slot]

    high1, total1, weighted1 = unstack(high), unstack(total), unstack(weighted)

    # The rows' own part.
    own_keys = key.float().repeat_interleave(group, dim=1) if group > 1 else key.float()
    own_values = value.float().repeat_interleave(group, dim=1) if group > 1 else value.float()
    scores = (query @ own_keys.transpose(-1, -2)) * scale
    high2, total2, weighted2 = _softmax_parts(scores.masked_fill(~visible[:, :, :, length:], -float("inf")), own_values)

    top = torch.maximum(high1, high2)
    first, second = torch.exp(high1 - top), torch.exp(high2 - top)
    out = (weighted1 * first + weighted2 * second) / (total1 * first + total2 * second)
    return out.to(dtype).transpose(1, 2).contiguous(), None


def _softmax_parts(scores, values):
    """(max, sum of exponentials, exponential-weighted values) of masked scores over their last
    axis; a query that sees nothing has max -inf and sums 0."""
    import torch

    high = scores.amax(dim=-1, keepdim=True)
    safe = torch.where(torch.isfinite(high), high, torch.zeros_like(high))
    weights = torch.exp(scores - safe)
    return high, weights.sum(dim=-1, keepdim=True), weights @ values

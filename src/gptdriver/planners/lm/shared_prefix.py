"""Forked rows attend to the cache they forked from in place (cascade attention).

When a row forks (a weighed meta action's branches, a sampled trajectory's samples), each fork
needs the keys and values of everything before the fork: the prompt and the thoughts, hundreds of
positions. Copying them into every fork's cache rows made the forks most of the decoder's peak
memory and of the trajectories' attention time. Instead, at a batch's first fork the cache as it
stands becomes the :class:`Trunk`, one row per row of the batch then, and is never copied; the
cache rows start empty and hold only what each row feeds from then on. A query attends to the
trunk row it continues and to its own row, in two parts whose softmax outputs are merged by
their log-sum-exps (as FlashAttention and cascade inference merge them)::

    out = o1 * exp(s1 - s) + o2 * exp(s2 - s),  s = log(exp(s1) + exp(s2))

where part ``i`` has the output ``o_i`` of a softmax over its own keys and the log ``s_i`` of the
sum of its scores' exponentials. Queries of the forks of one trunk row are stacked into one matrix product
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
    _biases: tuple | None = field(default=None, repr=False)  # biases() of the current call

    @property
    def length(self) -> int:
        """Cache columns the trunk holds: the first ``length`` columns of every row's mask."""
        return int(self.keys[0].shape[-2])

    def select(self, index) -> None:
        """Rows ``index`` (a long tensor) of the batch go on, in that order (as the cache's rows)."""
        self.parent = self.parent[index]
        self._groups = self._biases = None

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

    def biases(self, attention_mask, group: int, dtype):
        """The additive masks (0 where a query sees a key, -inf elsewhere) of one call, the same for
        every layer: the trunk's, its queries stacked as :func:`attention` stacks them, (trunk rows,
        1, group x forks x queries, length); and the rows' own, (rows, 1, queries, own columns).
        An empty stacking slot sees the whole trunk (its output is never read)."""
        import torch

        if self._biases is not None and self._biases[0] is attention_mask and self._biases[1:3] == (group, dtype):
            return self._biases[3]
        slot, forks = self.groups()
        visible = attention_mask.bool()
        rows, length, queries = self.keys[0].shape[0], self.length, visible.shape[2]
        sees = visible.new_ones((rows, forks, queries, length))
        sees[self.parent, slot] = visible[:, 0, :, :length]
        sees = sees.reshape(rows, 1, 1, forks * queries, length).expand(rows, 1, group, forks * queries, length)
        sees = sees.reshape(rows, 1, group * forks * queries, length)

        def bias(mask):
            return torch.zeros(mask.shape, dtype=dtype, device=mask.device).masked_fill_(~mask, -float("inf"))

        # The mask is held so that its memory, and so its identity, cannot pass to the next call's.
        self._biases = (attention_mask, group, dtype, (bias(sees), bias(visible[:, :, :, length:])))
        return self._biases[3]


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
    batch, heads, queries, dim = query.shape
    group = heads // key.shape[1]
    trunk_bias, own_bias = trunk.biases(attention_mask, group, query.dtype)
    slot, forks = trunk.groups()
    layer = module.layer_idx
    rows, kv_heads = trunk.keys[layer].shape[:2]

    # The trunk part: the queries of each trunk row's forks side by side, (trunk rows, kv heads,
    # group x forks x queries, dim), so grouped-query heads share their key head too.
    stacked = query.new_zeros((rows, forks, heads, queries, dim))
    stacked[trunk.parent, slot] = query
    stacked = stacked.permute(0, 2, 1, 3, 4).reshape(rows, kv_heads, group * forks * queries, dim)
    # Under autocast the queries, the cache and the trunk need not share a dtype: the queries' rules.
    out1, lse1 = _attend(
        stacked, trunk.keys[layer].to(query.dtype), trunk.values[layer].to(query.dtype), trunk_bias, scale
    )

    def unstack(part):  # (trunk rows, kv heads, group x forks x queries, ...) -> (batch, heads, queries, ...)
        tail = part.shape[3:]
        part = part.reshape(rows, heads, forks, queries, *tail).transpose(1, 2)
        return part[trunk.parent, slot]

    out1, lse1 = unstack(out1), unstack(lse1[..., None])

    # The rows' own part.
    key, value = key.to(query.dtype), value.to(query.dtype)
    own_keys = key.repeat_interleave(group, dim=1) if group > 1 else key
    own_values = value.repeat_interleave(group, dim=1) if group > 1 else value
    out2, lse2 = _attend(query, own_keys, own_values, own_bias, scale)
    lse2 = lse2[..., None]

    total = torch.logaddexp(lse1, lse2)
    out = out1.float() * torch.exp(lse1 - total) + out2.float() * torch.exp(lse2 - total)
    return out.to(query.dtype).transpose(1, 2).contiguous(), None


def _attend(query, keys, values, bias, scale, fused: bool | None = None):
    """Softmax attention of (batch, heads, queries, dim) queries over (batch, heads, keys, dim),
    ``bias`` (batch, 1, queries, keys) added to the scores (0 or -inf): the output and, float32,
    the (batch, heads, queries) log of each query's sum of exponentials (every query sees a key).

    On a CPU it is torch's fused flash-attention kernel, the one ``scaled_dot_product_attention``
    runs there, which also returns that log-sum-exp; elsewhere (or ``fused`` False), the matrix
    products."""
    import torch

    if query.device.type == "cpu" if fused is None else fused:
        out, lse = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu(
            query, keys, values, 0.0, False, attn_mask=bias, scale=scale
        )
        return out, lse.float()
    scores = (query.float() @ keys.float().transpose(-1, -2)) * scale + bias.float()
    lse = torch.logsumexp(scores, dim=-1)
    return torch.exp(scores - lse[..., None]) @ values.float(), lse

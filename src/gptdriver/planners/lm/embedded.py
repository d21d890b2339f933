"""The embedded model: a small Llama-style decoder built from a ``transformers`` config.

Llama-style blocks (RMSNorm, rotary positions, SwiGLU, no biases, tied embeddings), the fastest
per parameter of those measured on a CPU. The default is 4 layers x 256 hidden (its size and speed:
the checkpoint's model card and docs/models.md). The model is a normal Hugging Face model:
``save_pretrained`` / ``AutoModelForCausalLM.from_pretrained``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from gptdriver.errors import GptDriverError


@dataclass(frozen=True)
class EmbeddedModelConfig:
    """hidden_size, num_layers, num_heads: the transformer's width, depth and attention heads.
    intermediate_size: the SwiGLU width (about 8/3 x hidden, as in Llama).
    max_positions: the longest prompt + answer in tokens.
    """

    hidden_size: int = 256
    num_layers: int = 4
    num_heads: int = 4
    intermediate_size: int = 688
    max_positions: int = 2048

    def __post_init__(self):
        for name in ("hidden_size", "num_layers", "num_heads", "intermediate_size", "max_positions"):
            if getattr(self, name) <= 0:
                raise GptDriverError(f"embedded model {name} must be positive, got {getattr(self, name)}")
        if self.hidden_size % self.num_heads:
            raise GptDriverError(
                f"embedded model hidden size {self.hidden_size} must be a multiple of its {self.num_heads} heads"
            )

    def to_dict(self) -> dict:
        return asdict(self)


# Named sizes for the command line: tiny for tests and smoke runs, small (the default) and medium.
# Medium is for runs at a larger scale (a GPU, or thousands more steps): on the CPU, at equal time,
# it lost to small (docs/results.md, "Levers kept for a larger scale").
EMBEDDED_SIZES: dict[str, EmbeddedModelConfig] = {
    "tiny": EmbeddedModelConfig(hidden_size=64, num_layers=2, num_heads=2, intermediate_size=172),
    "small": EmbeddedModelConfig(),
    "medium": EmbeddedModelConfig(hidden_size=384, num_layers=6, num_heads=6, intermediate_size=1024),
}


def embedded_size(name: str) -> EmbeddedModelConfig:
    try:
        return EMBEDDED_SIZES[name]
    except KeyError:
        raise GptDriverError(f"unknown embedded model size {name!r}; choose {', '.join(EMBEDDED_SIZES)}") from None


def build_embedded_model(config: EmbeddedModelConfig, tokenizer, seed: int = 0):
    """A freshly initialised ``LlamaForCausalLM`` sized for ``tokenizer`` (seeded)."""
    import torch
    from transformers import LlamaConfig, LlamaForCausalLM

    model_config = LlamaConfig(
        vocab_size=len(tokenizer),
        hidden_size=config.hidden_size,
        intermediate_size=config.intermediate_size,
        num_hidden_layers=config.num_layers,
        num_attention_heads=config.num_heads,
        num_key_value_heads=config.num_heads,
        max_position_embeddings=config.max_positions,
        tie_word_embeddings=True,
        pad_token_id=tokenizer.pad_token_id,
        eos_token_id=tokenizer.eos_token_id,
        bos_token_id=None,
    )
    torch.manual_seed(seed)
    model = LlamaForCausalLM(model_config)
    model.generation_config.pad_token_id = tokenizer.pad_token_id
    model.generation_config.eos_token_id = tokenizer.eos_token_id
    return model


def parameter_count(model) -> int:
    """Distinct parameters (tied weights counted once)."""
    return sum(p.numel() for p in {id(p): p for p in model.parameters()}.values())

"""Flax-free neural-network modules: `init_*(key, cfg) -> params`, `apply_*(params, ...)`."""

from vinejax.nn.attention import (
    AttentionConfig,
    apply_attention,
    block_mask,
    cache_causal_mask,
    cache_slots,
    causal_mask,
    init_attention,
    init_kv_cache,
    prefix_lm_mask,
)
from vinejax.nn.core import (
    DenseConfig,
    EmbedConfig,
    NormConfig,
    apply_dense,
    apply_embed,
    apply_norm,
    embed_logits,
    init_dense,
    init_embed,
    init_norm,
)
from vinejax.nn.lora import LoraConfig, add_lora, combine, lora_mask, merge_lora, partition
from vinejax.nn.transformer import (
    TransformerConfig,
    apply_block,
    apply_stack,
    apply_transformer,
    init_block,
    init_stack,
    init_stack_cache,
    init_transformer,
    lm_logits,
    take_cache_rows,
)

__all__ = [name for name in dir() if not name.startswith("_")]

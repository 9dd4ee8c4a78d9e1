"""Pure-functional merging ops: HTTM, FastVGGT and dense attention behind one interface."""

from httm_jax.ops.aggregate import (
    aggregation_impl,
    centroids_without_outliers,
    cluster_means,
    deviations,
    select_outliers,
)
from httm_jax.ops.attention import dense_attention, ragged_attention
from httm_jax.ops.config import FastVGGTConfig, HTTMConfig
from httm_jax.ops.fastvggt import fastvggt_attention
from httm_jax.ops.httm import httm_attention
from httm_jax.ops.matching import match_blocks, select_dst
from httm_jax.ops.merge import GlobalAttention, merge_attention
from httm_jax.ops.reorder import TemporalReorder, block_classes, temporal_reorder_index

__all__ = [
    "GlobalAttention",
    "HTTMConfig",
    "FastVGGTConfig",
    "dense_attention",
    "ragged_attention",
    "httm_attention",
    "fastvggt_attention",
    "merge_attention",
    "temporal_reorder_index",
    "TemporalReorder",
    "block_classes",
    "select_dst",
    "match_blocks",
    "cluster_means",
    "deviations",
    "centroids_without_outliers",
    "select_outliers",
    "aggregation_impl",
]

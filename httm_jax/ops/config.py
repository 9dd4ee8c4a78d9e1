"""Configs of the merging strategies. Frozen dataclasses: hashable, static under jit."""

from __future__ import annotations

import dataclasses

_AGGREGATIONS = ("auto", "xla", "pallas")
_QUANTILES = ("exact", "histogram")
_DST = ("strided", "random")


def _check_ratio(name: str, value: float, *, hi_open: bool = True) -> None:
    ok = 0.0 <= value < 1.0 if hi_open else 0.0 <= value <= 1.0
    if not ok:
        rng = "[0, 1)" if hi_open else "[0, 1]"
        raise ValueError(f"{name}={value!r} is out of range: it must lie in {rng}")


def check_int(name: str, value: int, lo: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < lo:
        raise ValueError(f"{name}={value!r} is invalid: it must be an integer >= {lo}")


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name}={value!r} is unknown: choose one of {', '.join(choices)}")


@dataclasses.dataclass(frozen=True)
class HTTMConfig:
    """HTTM (head-wise temporal token merging) settings; see HTTM_SPEC.md.

    spatial_block (n_s): patch tokens of one frame per merging block.
    temporal_block (n_t): frames per temporal group (clipped to the sequence length).
    q_merge_ratio / kv_merge_ratio: fraction of a block's tokens merged away for queries / keys+values.
    q_outlier_ratio: global fraction of (head, patch token) queries that leave their cluster.
    first_frame_anchor: every frame-0 token of a block is a dst (kept as its own cluster).
    proportional_attention: add log(cluster size) of each merged key to the logits.
    num_special_tokens: per-frame tokens (camera + registers) that never merge.
    dst_mode: "strided" (deterministic) or "random" (seeded by `seed`).
    aggregation: "auto" (Pallas on GPU, XLA elsewhere), "xla" or "pallas".
    quantile: "exact" (top_k) or "histogram" (radix histogram; exact for distinct deviations).
    There is no per-head outlier cap (the former `outlier_capacity` is gone): the budget largest
    deviations over all heads are the outliers, however they fall over the heads.
    """

    spatial_block: int = 128
    temporal_block: int = 30
    q_merge_ratio: float = 0.9
    q_outlier_ratio: float = 0.1
    kv_merge_ratio: float = 0.7
    first_frame_anchor: bool = True
    proportional_attention: bool = False
    num_special_tokens: int = 5
    dst_mode: str = "strided"
    seed: int = 0
    aggregation: str = "auto"
    quantile: str = "exact"

    def __post_init__(self):
        check_int("spatial_block", self.spatial_block, 1)
        check_int("temporal_block", self.temporal_block, 1)
        _check_ratio("q_merge_ratio", self.q_merge_ratio)
        _check_ratio("kv_merge_ratio", self.kv_merge_ratio)
        _check_ratio("q_outlier_ratio", self.q_outlier_ratio)
        check_int("num_special_tokens", self.num_special_tokens, 0)
        _check_choice("dst_mode", self.dst_mode, _DST)
        _check_choice("aggregation", self.aggregation, _AGGREGATIONS)
        _check_choice("quantile", self.quantile, _QUANTILES)

    @property
    def block_size(self) -> int:
        """n_b = n_s * n_t before clipping n_t to the sequence length."""
        return self.spatial_block * self.temporal_block


@dataclasses.dataclass(frozen=True)
class FastVGGTConfig:
    """FastVGGT's token merging (the baseline): one assignment shared by all heads.

    merge_ratio: r = min(#candidates, int(merge_ratio * L)) of the candidate src tokens (the most similar to
        their dst) merge, as in FastVGGT (0.9 merges every candidate: about a third of the tokens remain).
    protected_ratio: fraction of positions (evenly strided) that are never merged.
    cell: (rows, cols) of the patch cells from which one random dst token is drawn (laid out contiguously
        as the repository does: see httm_jax.ops.fastvggt).
    random_dst: False is the repository's deterministic `no_rand` variant (no per-cell dst at all).
    seed: PRNG seed of the per-cell dst choice (fixed: deterministic).
    """

    merge_ratio: float = 0.9
    protected_ratio: float = 0.1
    cell: tuple[int, int] = (2, 2)
    random_dst: bool = True
    num_special_tokens: int = 5
    seed: int = 0

    def __post_init__(self):
        _check_ratio("merge_ratio", self.merge_ratio)
        _check_ratio("protected_ratio", self.protected_ratio)
        if not (isinstance(self.cell, tuple) and len(self.cell) == 2 and all(
                isinstance(c, int) and c >= 1 for c in self.cell)):
            raise ValueError(f"cell={self.cell!r} is invalid: it must be a tuple of two integers >= 1")
        check_int("num_special_tokens", self.num_special_tokens, 0)

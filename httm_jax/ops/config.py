"""Configs of the merging strategies. Frozen dataclasses: hashable, static under jit."""

from __future__ import annotations

import dataclasses

from httm_jax.utils.backend import check_int

_AGGREGATIONS = ("auto", "xla", "pallas")
_QUANTILES = ("exact", "histogram")
_DST = ("strided", "random")


def _check_ratio(name: str, value: float, *, hi_open: bool = True) -> None:
    ok = 0.0 <= value < 1.0 if hi_open else 0.0 <= value <= 1.0
    if not ok:
        rng = "[0, 1)" if hi_open else "[0, 1]"
        raise ValueError(f"{name}={value!r} is out of range: it must lie in {rng}")


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name}={value!r} is unknown: choose one of {', '.join(choices)}")


@dataclasses.dataclass(frozen=True)
class HTTMConfig:
    """HTTM (head-wise temporal token merging) settings; see docs/HTTM.md.

    spatial_block (n_s): patch tokens of one frame per merging block.
    temporal_block (n_t): frames per temporal group (clipped to the sequence length).
    q_merge_ratio / kv_merge_ratio: fraction of a block's tokens merged away for queries / keys+values.
    q_outlier_ratio: global fraction of (head, patch token) queries that leave their cluster.
    Users speak of the kept fractions instead: q = 1 - q_merge_ratio + q_outlier_ratio (query rows kept:
    centroids + outliers), kv = 1 - kv_merge_ratio (keys kept); the paper's setting, the default, is q 0.2 /
    kv 0.3. `HTTMConfig.from_keep(q, kv)` builds a config from them, `keep_fractions(config)` reads them back.
    first_frame_anchor: every frame-0 token of a block is a dst (kept as its own cluster).
    proportional_attention: add log(cluster size) of each merged key to the logits.
    num_special_tokens: per-frame tokens (camera + registers) that never merge.
    dst_mode: "strided" (deterministic) or "random" (seeded by `seed`).
    aggregation: "auto" (Pallas on GPU, XLA elsewhere), "xla" or "pallas".
    quantile: "exact" (top_k) or "histogram" (radix histogram; exact for distinct deviations).
    There is no per-head outlier cap: the budget largest deviations over all heads are the outliers, however
    they fall over the heads.

    Candidates beyond the paper (off by default):
    dst_ratio: ToMe-style top-r matching. Of the k = round((1 - ratio) n) clusters a block keeps, only
        round(dst_ratio * k) are strided (or random) dst tokens (plus the frame-0 anchors); the r = n - k src
        most similar to their dst merge, the remaining least similar src stay unmerged as their own
        clusters, so the kept count is the paper's. 1.0 (default): every kept cluster is a dst (the paper).
    spatial_tile: (rows, cols) of the patch grid forming one spatial block (e.g. (8, 16)) instead of n_s
        consecutive row-major tokens; then spatial_block is ignored (n_s = rows * cols) and the attention
        call needs the patch grid (patch_hw). None (default): row-major runs of spatial_block tokens.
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
    # candidates beyond the paper (off by default)
    dst_ratio: float = 1.0
    spatial_tile: tuple[int, int] | None = None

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
        if not (isinstance(self.dst_ratio, (int, float)) and not isinstance(self.dst_ratio, bool)
                and 0.0 < self.dst_ratio <= 1.0):
            raise ValueError(f"dst_ratio={self.dst_ratio!r} is out of range: it must lie in (0, 1] (the fraction "
                             "of a block's kept clusters that are dst tokens; 1.0 = the paper's matching)")
        if self.spatial_tile is not None:
            t = self.spatial_tile
            if not (isinstance(t, tuple) and len(t) == 2 and all(
                    isinstance(c, int) and not isinstance(c, bool) and c >= 1 for c in t)):
                raise ValueError(f"spatial_tile={t!r} is invalid: it must be None or a tuple (rows, cols) of two "
                                 "integers >= 1 (a rectangle of the patch grid)")

    @classmethod
    def from_keep(cls, q: float = 0.2, kv: float = 0.3, **fields) -> "HTTMConfig":
        """The config keeping fractions q of the query rows and kv of the keys (see `with_keep_fractions`; the
        other fields from `fields`). from_keep() is HTTMConfig() (the paper's q 0.2 / kv 0.3)."""
        return with_keep_fractions(cls(**fields), q, kv)

    @property
    def effective_spatial_block(self) -> int:
        """n_s: rows * cols of spatial_tile when set, else spatial_block."""
        if self.spatial_tile is not None:
            return self.spatial_tile[0] * self.spatial_tile[1]
        return self.spatial_block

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


# ---------------------------------------------------------------- kept fractions (study grid, schedules)


def keep_fractions(config: HTTMConfig) -> tuple[float, float]:
    """(q, kv): the fractions of a block's patch tokens an HTTMConfig keeps as query rows (centroids +
    outliers) and as keys/values (centroids). The paper's setting is (0.2, 0.3)."""
    return (1.0 - config.q_merge_ratio) + config.q_outlier_ratio, 1.0 - config.kv_merge_ratio


def with_keep_fractions(config: HTTMConfig, q: float, kv: float) -> HTTMConfig:
    """`config` set to keep fractions (q, kv) (see `keep_fractions`); q splits into centroids and outliers
    in the proportion of `config` (the paper: half and half; all centroids when it has no outliers)."""
    for name, val in (("q", q), ("kv", kv)):
        if not (isinstance(val, (int, float)) and not isinstance(val, bool) and 0.0 < val <= 1.0):
            raise ValueError(f"kept fraction {name}={val!r} is out of range: it must lie in (0, 1]")
    q0, _ = keep_fractions(config)
    share = config.q_outlier_ratio / q0 if q0 > 0 else 0.0
    out = round(q * share, 12)  # rounded: the paper's (0.2, 0.3) gives exactly HTTMConfig()'s ratios
    return dataclasses.replace(config, q_merge_ratio=min(round(1.0 - (q - out), 12), 1.0 - 1e-9),
                               q_outlier_ratio=out, kv_merge_ratio=min(round(1.0 - kv, 12), 1.0 - 1e-9))


# ---------------------------------------------------------------- the merge registry: name <-> config

MERGE_NAMES = ("dense", "fastvggt", "httm")
_KINDS = {"fastvggt": FastVGGTConfig, "httm": HTTMConfig}


def merge_config(name: str, *, q: float | None = None, kv: float | None = None, **fields):
    """A merge by name -> its config, the one map from a name to a merge that every command, benchmark and
    analysis uses: "dense" -> None (dense attention), "fastvggt" -> FastVGGTConfig(**fields), "httm" ->
    HTTMConfig(**fields), or, given kept fractions q / kv (HTTM only), HTTMConfig.from_keep(q, kv, **fields)
    (a missing one of the two: the paper's 0.2 / 0.3)."""
    if name not in MERGE_NAMES:
        raise ValueError(f"merge {name!r} is unknown: choose one of {', '.join(MERGE_NAMES)}")
    if name == "dense":
        if fields or q is not None or kv is not None:
            given = sorted(fields) + [k for k, v in (("q", q), ("kv", kv)) if v is not None]
            raise ValueError(f"dense attention takes no merge settings, got {given}")
        return None
    if q is None and kv is None:
        return _KINDS[name](**fields)
    if name != "httm":
        raise ValueError(f"kept fractions q / kv set HTTM's merge, not {name}'s (drop them or use merge 'httm')")
    return HTTMConfig.from_keep(0.2 if q is None else q, 0.3 if kv is None else kv, **fields)


def merge_name(merge) -> str:
    """The inverse of `merge_config`: None -> "dense", a FastVGGTConfig -> "fastvggt", an HTTMConfig -> "httm"."""
    if merge is None:
        return "dense"
    for name, kind in _KINDS.items():
        if isinstance(merge, kind):
            return name
    raise ValueError(f"{type(merge).__name__} is not a merge config: pass None, an HTTMConfig or a FastVGGTConfig")

"""httm_jax.study (issue 17): grid and option parsing, the ratio schedule, variants, the summary, FLOPs.

The end-to-end run (dense + a config on the tiny model, JSON + plot) is `test_cli.py::test_study_cli`.
"""

import dataclasses

import numpy as np
import pytest

from httm_jax import HTTMConfig
from httm_jax import study
from httm_jax.models.vggt import VGGTConfig
from httm_jax.ops.config import keep_fractions


def test_parse_grid():
    assert study.parse_grid(["q=0.1,0.2", "kv=0.3"]) == {"q": [0.1, 0.2], "kv": [0.3]}
    for bad in (["q=0.1"], ["q=0.1", "kv=x"], ["q=0.1", "kv=1.5"], ["q=0.1", "q=0.2", "kv=0.3"], ["r=1", "kv=1"]):
        with pytest.raises(ValueError):
            study.parse_grid(bad)


def test_parse_options():
    assert study.parse_options("paper") == {}
    got = study.parse_options("dst_ratio=0.5+spatial_tile=8x16+proportional_attention=1+schedule=ramp_up")
    assert got == {"dst_ratio": 0.5, "spatial_tile": (8, 16), "proportional_attention": True, "schedule": "ramp_up"}
    assert study.parse_options("temporal_block=4") == {"temporal_block": 4}
    for bad in ("nope=1", "dst_ratio", "q_merge_ratio=0.5", "schedule=zigzag", "spatial_tile=8", "first_frame_anchor=maybe"):
        with pytest.raises(ValueError):
            study.parse_options(bad)
    assert study.option_name({"spatial_tile": (8, 16), "dst_ratio": 0.5}) == "spatial_tile=8x16+dst_ratio=0.5"


@pytest.mark.parametrize("kind", study.SCHEDULES)
def test_schedule_keeps_the_mean_in_few_runs(kind):
    layers = [0, 2, 3, 4, 5, 6, 7]
    sch = study.schedule(kind, 0.2, 0.3, layers, 8)
    qs = np.array([sch[i][0] for i in layers])
    kvs = np.array([sch[i][1] for i in layers])
    assert qs.mean() == pytest.approx(0.2) and kvs.mean() == pytest.approx(0.3)
    assert len(set(qs.round(9))) == 3                       # three runs of layers (three scans)
    assert (np.diff(qs) >= 0).all() if kind == "ramp_up" else (np.diff(qs) <= 0).all()
    assert sch[1] == (0.2, 0.3)


def test_grid_variants():
    cfg = VGGTConfig(depth=4, enable_track=False, enable_depth=False, enable_point=False)
    vs = study.grid_variants(cfg, {"q": [0.15, 0.2], "kv": [0.3]}, [{}, {"dst_ratio": 0.5, "schedule": "ramp_down"}])
    assert [v["name"] for v in vs] == ["paper q=0.15 kv=0.3", "paper q=0.2 kv=0.3",
                                       "dst_ratio=0.5+schedule=ramp_down q=0.15 kv=0.3",
                                       "dst_ratio=0.5+schedule=ramp_down q=0.2 kv=0.3"]
    assert keep_fractions(vs[1]["config"].merge) == pytest.approx((0.2, 0.3))
    assert vs[1]["config"].merge == HTTMConfig()              # the paper point is exactly the defaults
    assert vs[0]["config"].merge_schedule is None and vs[3]["config"].merge.dst_ratio == 0.5
    assert len(vs[3]["config"].merge_schedule) == 4


def _row(option, q, kv, err, flops):
    return {"name": f"{option} q={q} kv={kv}", "option": option, "q": q, "kv": kv,
            "error": dict(zip(study.ERROR_KEYS, err)), "flops": {"total": flops}}


def test_summarise_and_front():
    rows = [_row("paper", 0.2, 0.3, (1.0, 1.0, 1.0), 10.0), _row("paper", 0.15, 0.25, (1.2, 0.9, 1.0), 8.0),
            _row("x", 0.2, 0.3, (0.9, 0.9, 0.8), 10.0), _row("x", 0.15, 0.3, (0.95, 1.0, 1.0), 9.0)]
    s = study.summarise(rows)
    assert s["paper"] == "paper q=0.2 kv=0.3"
    assert s["options"]["paper"]["cheapest_matching_paper"]["name"] == "paper q=0.2 kv=0.3"
    assert s["options"]["x"]["wins_all"] and s["options"]["x"]["ratio_to_paper"]["pose_enc"] == pytest.approx(0.8)
    assert s["options"]["x"]["cheapest_matching_paper"] == {"name": "x q=0.15 kv=0.3", "q": 0.15, "kv": 0.3,
                                                            "flops_vs_paper": 0.9}
    assert study.pareto_front([(10, 1.0), (8, 1.2), (9, 1.3), (12, 0.5)]) == [(8, 1.2), (10, 1.0), (12, 0.5)]


def test_flops_count_kept_rows_and_matching():
    cfg = VGGTConfig(depth=2, enable_track=False, enable_depth=False, enable_point=False, enable_camera=False,
                     merge=HTTMConfig(spatial_block=8, temporal_block=2))           # H 16, E 64
    dense = study.attention_flops(dataclasses.replace(cfg, merge=None), 2, 5 + 16)
    assert dense["total"] == pytest.approx(2 * 4 * 64 * 16 * 42 * 42) and dense["matching"] == 0
    st = {"layer": np.array([0, 1]), "q_kept": np.full((2, 1, 16), 20.0), "k_kept": np.full((2, 1, 16), 10.0)}
    m = study.attention_flops(cfg, 2, 5 + 16, st)
    assert m["attention"] == pytest.approx(2 * 4 * 64 * 16 * 20 * 10)
    # two blocks of 16 (n_t 2 x n_s 8): q: 2 strided dst + 7 more frame-0 anchors = 9 candidates for 7 src
    assert m["matching"] == pytest.approx(2 * study.matching_flops(cfg.merge, 2, 21, 16, 64))
    assert study.matching_flops(cfg.merge, 2, 21, 1, 1) == 2 * 2 * (7 * 9 + 6 * 10)   # k: 10 dst, 6 src
    # top-r: the dot products are those of the candidate (match) plan, not of the cluster layout
    from httm_jax.ops.httm import httm_plan

    top_cfg = HTTMConfig(spatial_block=8, temporal_block=2, dst_ratio=0.5)
    plan = httm_plan(2, 21, 1, top_cfg)
    want = sum(int(((t.match.dst_id < 0).sum(1) * t.match.num_clusters).sum())
               for t in (plan.q_top_r[0], plan.k_top_r[0]))
    assert study.matching_flops(top_cfg, 2, 21, 1, 1) == 2 * want

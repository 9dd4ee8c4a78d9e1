"""httm_jax.eval.study: grid and option parsing, the ratio schedule, variants, the summary, FLOPs.

The end-to-end run (dense + a config on the tiny model, JSON + plot) is `tests/cli/test_cli.py::test_study_cli`.
"""

import dataclasses

import numpy as np
import pytest

from httm_jax import HTTMConfig
from httm_jax.eval import study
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


def _rot(axis, deg):
    """3x3 rotation about a unit `axis` by `deg` degrees (Rodrigues)."""
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.deg2rad(deg)
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


@pytest.mark.slow
def test_study_scores_against_ground_truth(fixtures_dir, tmp_path, monkeypatch):
    """`run_study(gt=...)` (the --gt path): a synthetic GT made from the dense reference's own reconstruction,
    moved by a known Sim(3) (scale 2.5) and with one camera turned by a known 12 degrees. Dense must score ~0
    Chamfer with alignment scale 2.5 and rotation errors {0, 12, 12} deg; the merged config's GT scores must
    equal an independent evaluation of its own outputs against the same GT. The study scores the
    predictions.npz `httm-vggt reconstruct` writes, so the frames whose cameras cannot place a point (the tiny
    model predicts fy = inf for some) have no depth points there and are left out of the Chamfer scores."""
    from safetensors.numpy import load_file

    from httm_jax.io.export import unusable_cameras, without_unusable_cameras
    from httm_jax.models.vggt import VGGTConfig
    from httm_jax.weights.config import read_config
    from httm_jax.utils.metrics import pose_metrics, reconstruction_metrics
    from httm_jax.weights.keys import from_torch_state_dict

    cfg = read_config(fixtures_dir / "tiny" / "config.json", enable_track=False)
    params = from_torch_state_dict({k: v for k, v in load_file(fixtures_dir / "tiny" / "weights.safetensors").items()
                                    if not k.startswith("track_head")}, cfg)
    cfg = dataclasses.replace(cfg, enable_point=False)       # points: depth unprojected with the cameras
    rng = np.random.default_rng(0)
    base = rng.uniform(0.2, 0.8, (1, 1, 42, 56, 3))
    images = np.clip(base + 0.1 * rng.standard_normal((1, 3, 42, 56, 3)), 0, 1).astype(np.float32)
    hw = images.shape[2:4]
    names = [f"f{i}.png" for i in range(3)]
    gt_path = tmp_path / "gt.npz"
    scale, rot, shift = 2.5, _rot([1.0, 2.0, 3.0], 40.0), np.array([0.5, -1.0, 2.0])
    outputs = []
    forward = study._forward

    def recording_forward(config, params, images):
        """The study's own forward; the first call (the dense reference) also writes the GT from its output
        (before the study scores dense against it), so the test compiles no model of its own."""
        out = forward(config, params, images)
        if not outputs:
            pts = study._points(out, hw)                                 # [S, H, W, 3]
            ext, _ = study._cameras(out, hw)                             # [S, 3, 4] camera-from-world
            gt_pts = scale * pts @ rot.T + shift                         # X' = s R X + T
            # the same cameras in the moved world: x_cam' = s x_cam = (R_c R^T) X' + (s t_c - R_c R^T T)
            gt_rot = ext[:, :, :3] @ rot.T
            gt_ext = np.concatenate([gt_rot, (scale * ext[:, :, 3] - gt_rot @ shift)[..., None]], -1)
            gt_ext[2, :, :3] = _rot([0.0, 1.0, 0.0], 12.0) @ gt_ext[2, :, :3]   # camera 2 turned by 12 deg
            np.savez(gt_path, extrinsics=gt_ext, world_points=gt_pts, frames=np.asarray(names))
        outputs.append(out)
        return out

    monkeypatch.setattr(study, "_forward", recording_forward)
    variants = study.grid_variants(cfg, {"q": [0.2], "kv": [0.3]}, [{}])
    res = study.run_study(cfg, params, images, variants, gt=str(gt_path), frame_names=names, repeats=1,
                          log=lambda *a: None)
    assert len(outputs) == 2                                             # dense, then the merged config
    with np.load(gt_path) as d:
        gt_pts, gt_ext = d["world_points"], d["extrinsics"]

    g = res["dense"]["gt"]
    usable = int(np.count_nonzero(~unusable_cameras(*study._cameras(outputs[0], hw))))
    assert usable >= 1 and g["num_frames"] == 3 and g["num_points"] == usable * 42 * 56
    assert g["alignment_scale"] == pytest.approx(scale, rel=1e-4)
    extent = np.linalg.norm(gt_pts.reshape(-1, 3).std(0))
    assert g["chamfer"] < 1e-4 * extent and g["accuracy_median"] < 1e-4 * extent
    assert g["rotation_error_mean_deg"] == pytest.approx(8.0, abs=1e-2)   # pairs (0,1), (0,2), (1,2): 0, 12, 12
    assert g["RRA@5"] == pytest.approx(1 / 3) and g["RRA@15"] == 1.0

    # the merged config: its GT scores are those of its own reconstruction against the GT
    out = outputs[1]
    v_ext, v_intr = study._cameras(out, hw)
    want = reconstruction_metrics(without_unusable_cameras(study._points(out, hw), v_ext, v_intr), gt_pts)
    want.update(pose_metrics(v_ext, gt_ext))
    got = res["rows"][0]["gt"]
    for key in ("chamfer", "accuracy", "completeness", "alignment_scale", "rotation_error_mean_deg", "RRA@5",
                "AUC@30"):
        assert got[key] == pytest.approx(want[key], rel=1e-3, abs=1e-6), key
    assert got["chamfer"] > g["chamfer"] and res["rows"][0]["error"]["points"] > 0

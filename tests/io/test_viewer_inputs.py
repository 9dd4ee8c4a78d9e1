"""`httm-vggt view` and `bench --json` on inputs that are not what they expect (no browser here: the page
itself is checked in test_viewer.py): points at the edge of float32, a file where a folder is expected."""
import dataclasses
import json
import re

import numpy as np

from httm_jax import cli
from httm_jax.io.viewer import write_viewer
from tests.io.test_export_colmap import synthetic_recon


def _strip(s):
    return " ".join(s.split())


def test_points_at_the_edge_of_float32_give_a_strict_json_page(tmp_path):
    rec = synthetic_recon(s=3, h=28, w=42)
    pts = np.full_like(rec.world_points_from_depth, 3e38)   # finite float32, whose float32 mean overflows
    pts[2, :5] = -3e38
    info = write_viewer(dataclasses.replace(rec, world_points_from_depth=pts), tmp_path / "v.html")
    html = (tmp_path / "v.html").read_text()
    payload = json.loads(re.search(r'<script id="data" type="application/json">(.*?)</script>', html, re.S)
                         .group(1).replace("<\\/", "</"),
                         parse_constant=lambda c: (_ for _ in ()).throw(AssertionError(c)))
    view = payload["view"]
    assert all(np.isfinite(view["target"])) and np.isfinite(view["distance"]) and view["distance"] > 0
    assert info["num_points"] == 28 * 42 * 3


def test_view_of_a_file_says_the_folder_is_expected(tmp_path, capsys):
    rec = synthetic_recon(s=2, h=28, w=42)
    rec.save(tmp_path / "rec", preview=False)
    assert cli.main(["view", str(tmp_path / "rec" / "cameras.json"), "--quiet"]) == 1
    err = _strip(capsys.readouterr().err)
    assert (f"{tmp_path / 'rec' / 'cameras.json'} is a file: view takes the reconstruction folder written by "
            f"`httm-vggt reconstruct` (the one holding predictions.npz): httm-vggt view {tmp_path / 'rec'}") in err, err
    assert "is not a folder" not in err


def test_bench_json_of_another_suffix_says_what_is_expected(tmp_path, capsys):
    for path in (tmp_path / "user.html", tmp_path / "notes.txt"):
        if path.suffix == ".txt":
            path.write_text("mine")
        assert cli.main(["bench", "--json", str(path), "--frames", "1", "--merge", "dense", "--quiet"]) == 1
        err = _strip(capsys.readouterr().err)
        assert (f"--json {path} names a {path.suffix} file: give a .json file, or a folder to hold latency.json"
                in err), err
        assert not path.is_dir()

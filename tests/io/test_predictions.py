"""predictions.npz: the one writer (io.export.write_reconstruction) and the one reader
(utils.predictions.read_predictions) agree, every caller reads through the reader, and a bad file gets one
error naming the path, the field and the fix."""
import numpy as np
import pytest

from httm_jax import cli
from httm_jax import run as pipeline
from httm_jax.io import export
from httm_jax.eval.evaluation import load_prediction
from httm_jax.utils.predictions import ArrayInputError, read_predictions
from tests.io.test_export_colmap import synthetic_recon


@pytest.fixture
def saved(tmp_path):
    rec = synthetic_recon(s=2, h=14, w=28)
    rec.save(tmp_path / "rec", preview=False)
    return rec, tmp_path / "rec"


def _rewrite(folder, **changes):
    """The saved predictions.npz with fields replaced (None: removed), written back as the writer would."""
    arrays = read_predictions(folder)
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    export.write_npz(folder / "predictions.npz", arrays)


def test_round_trip_through_the_writer(saved):
    rec, folder = saved
    arrays = read_predictions(folder)
    assert read_predictions(folder / "predictions.npz").keys() == arrays.keys()       # the folder or its file
    for k, v in rec.arrays().items():
        want = np.asarray(v)
        if k == "world_points_from_depth":          # the writer's own unprojection is what it stores
            np.testing.assert_allclose(arrays[k], want, rtol=1e-5, atol=1e-6)
        else:
            np.testing.assert_array_equal(arrays[k], want, err_msg=k)
    assert [str(x) for x in arrays["frames"]] == rec.frame_names
    back = pipeline.Reconstruction.load(folder)
    assert back.frame_names == rec.frame_names and back.mode == "crop"
    np.testing.assert_array_equal(back.depth, rec.depth)
    np.testing.assert_array_equal(back.preprocess, rec.preprocess)
    pred = load_prediction(folder)                  # eval builds its Prediction from the same reader
    np.testing.assert_array_equal(pred.points_depth, arrays["world_points_from_depth"])
    np.testing.assert_array_equal(pred.points_map, arrays["world_points"])
    assert pred.frames == rec.frame_names and pred.mode == "crop"
    np.testing.assert_array_equal(pred.original_size_wh, rec.original_size_wh)


def test_missing_path_folder_and_non_npz_name_the_users_path(tmp_path):
    for p in (tmp_path / "nope", tmp_path):
        with pytest.raises(ArrayInputError) as e:
            read_predictions(p)
        assert str(e.value) == (f"no predictions found at {p}: pass a folder written by `httm-vggt reconstruct` "
                                "or its predictions.npz")
    (tmp_path / "predictions.npz").write_bytes(b"not a zip")
    with pytest.raises(ArrayInputError, match=r"predictions.npz is not a readable .npz of arrays .*: pass a folder "
                                              "written by `httm-vggt reconstruct`"):
        read_predictions(tmp_path)
    np.save(tmp_path / "one.npy", np.zeros(3))
    with pytest.raises(ArrayInputError, match="holds one array, not an .npz of named arrays"):
        read_predictions(tmp_path / "one.npy")


def test_a_missing_field_is_named(saved):
    _, folder = saved
    _rewrite(folder, depth=None, frames=None)
    with pytest.raises(ArrayInputError) as e:
        pipeline.Reconstruction.load(folder)
    msg = str(e.value)
    assert str(folder / "predictions.npz") in msg and "lacks `depth`, `frames`" in msg
    assert "run it again to write a complete reconstruction" in msg
    _rewrite(folder, world_points=None)
    with pytest.raises(ArrayInputError, match="lacks `world_points`"):
        load_prediction(folder)


@pytest.mark.parametrize("field, value, needle", [
    ("depth_conf", np.ones((2, 14, 27), np.float32),
     "`depth_conf` has shape [2, 14, 27] (float32); expected depth confidence [S, H, W] = [2, 14, 28] "
     "(S, H, W as in `depth`)"),
    ("extrinsics", np.zeros((3, 3, 4), np.float32),
     "`extrinsics` has shape [3, 3, 4] (float32); expected camera-from-world [R|t] [S, 3, 4] = [2, 3, 4] "
     "(S as in `depth`)"),
    ("pose_enc", np.zeros((2, 8), np.float32), "`pose_enc` has shape [2, 8]"),
    ("frames", np.array([1, 2]), "`frames` has shape [2] (int64): dtype int64 is not str"),
    ("mode", np.array("zoom"), "`mode` is 'zoom'; expected one of crop, pad"),
])
def test_a_wrong_shape_or_dtype_is_named(saved, field, value, needle):
    _, folder = saved
    _rewrite(folder, **{field: value})
    for read in (read_predictions, pipeline.Reconstruction.load, load_prediction):
        with pytest.raises(ArrayInputError) as e:
            read(folder)
        assert str(e.value).startswith(f"{folder / 'predictions.npz'}: ") and needle in str(e.value), str(e.value)


def test_pickled_fields_are_refused_and_unknown_fields_kept(saved):
    _, folder = saved
    arrays = read_predictions(folder)
    np.savez(folder / "predictions.npz", **arrays, notes=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ArrayInputError, match="field `notes` cannot be read .it holds pickled Python objects"):
        read_predictions(folder)
    export.write_npz(folder / "predictions.npz", {**arrays, "notes": np.array(["mine"])})
    assert str(read_predictions(folder)["notes"][0]) == "mine"


def test_depth_without_channel_axis_reads_as_one_channel(saved):
    _, folder = saved
    depth = read_predictions(folder)["depth"]
    _rewrite(folder, depth=depth[..., 0])
    np.testing.assert_array_equal(read_predictions(folder)["depth"], depth)


def test_the_writer_refuses_what_the_reader_would(tmp_path):
    arrays = synthetic_recon(s=2, h=14, w=28).arrays()
    arrays["pose_enc"] = arrays["pose_enc"][:1]
    with pytest.raises(ArrayInputError, match=r"reconstruction: `pose_enc` has shape \[1, 9\]"):
        export.write_reconstruction(tmp_path / "out", arrays, ["a", "b"], preview=False)
    assert list(tmp_path.iterdir()) == []                # refused before anything was written


def test_view_and_eval_of_a_bad_file_are_one_line(saved, tmp_path, capsys):
    _, folder = saved
    _rewrite(folder, intrinsics=np.zeros((2, 3), np.float32))
    np.savez(tmp_path / "gt.npz", extrinsics=np.eye(4)[None, :3].repeat(2, 0), world_points=np.zeros((2, 14, 28, 3)))
    for argv in (["view", str(folder), "--out", str(tmp_path / "v.html")],
                 ["eval", str(folder), str(tmp_path / "gt.npz")]):
        assert cli.main(argv) == 1
        err = capsys.readouterr().err
        assert "`intrinsics` has shape [2, 3]" in err and "Traceback" not in err, err

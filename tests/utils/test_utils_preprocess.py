"""load_and_preprocess_images against the golden outputs of the reference (tests/fixtures/preprocess.npz).

The two source files are copied into tests/fixtures/preprocess_inputs/ (kitchen/00.png, room/no_overlap_1.png).
Tolerance: exact (0.0). Both sides resize the same 8-bit image with PIL's bicubic filter and divide by 255 in
float32, so any difference is a porting bug.
"""
import pathlib
import warnings

import numpy as np
import pytest
from PIL import Image

from httm_jax.run import collect_image_paths
from httm_jax.utils.preprocess import ImageLoadError, list_images, load_and_preprocess_images, target_size_hw

INPUTS = pathlib.Path(__file__).resolve().parents[1] / "fixtures" / "preprocess_inputs"
FILES = [INPUTS / "kitchen_00.png", INPUTS / "room_no_overlap_1.png"]


@pytest.fixture(scope="module")
def golden(fixtures_dir):
    return np.load(fixtures_dir / "preprocess.npz")


@pytest.mark.parametrize("mode", ["crop", "pad"])
def test_matches_reference(golden, mode):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        x = load_and_preprocess_images(FILES, mode=mode)
    ref = golden[mode].transpose(0, 2, 3, 1)  # torch [S, 3, H, W] -> [S, H, W, 3]
    assert x.dtype == np.float32 and x.shape == ref.shape
    np.testing.assert_array_equal(x, ref)
    # crop: 779x520 -> 518x350 and 512x384 -> 518x392 differ, so a warning and white padding.
    if mode == "crop":
        assert any("different sizes" in str(w.message) for w in caught)
        assert np.all(x[0, :21] == 1.0) and np.all(x[0, -21:] == 1.0)
    else:
        assert not any("different sizes" in str(w.message) for w in caught)


def test_target_sizes():
    assert target_size_hw(779, 520, "crop") == (350, 518)
    assert target_size_hw(512, 384, "crop") == (392, 518)
    assert target_size_hw(400, 800, "crop") == (1036, 518)
    assert target_size_hw(400, 800, "pad") == (518, 252)   # 259 / 14 = 18.5 rounds half to even: 18 * 14
    assert target_size_hw(800, 400, "pad") == (252, 518)


def _save(path, arr, mode=None):
    Image.fromarray(arr, mode=mode).save(path)
    return path


def test_portrait_crop_and_pad(tmp_path):
    rng = np.random.default_rng(0)
    p = _save(tmp_path / "tall.png", rng.integers(0, 256, (300, 150, 3), dtype=np.uint8))
    crop = load_and_preprocess_images([p], mode="crop")
    assert crop.shape == (1, 518, 518, 3)           # 1036 tall, centre-cropped
    pad = load_and_preprocess_images([p], mode="pad")
    assert pad.shape == (1, 518, 518, 3)
    w = target_size_hw(150, 300, "pad")[1]
    left = (518 - w) // 2
    assert np.all(pad[0, :, :left] == 1.0) and np.all(pad[0, :, left + w:] == 1.0)
    assert not np.all(pad[0, :, left] == 1.0)


def test_rgba_is_composited_on_white(tmp_path):
    arr = np.zeros((28, 28, 4), dtype=np.uint8)
    arr[..., 0] = 255       # red, fully transparent except the left half
    arr[:, :14, 3] = 255
    p = _save(tmp_path / "a.png", arr, mode="RGBA")
    x = load_and_preprocess_images([p])
    assert x.shape == (1, 518, 518, 3)
    np.testing.assert_allclose(x[0, 200, 400], [1.0, 1.0, 1.0])   # transparent -> white
    np.testing.assert_allclose(x[0, 200, 50], [1.0, 0.0, 0.0])    # opaque red stays red


def test_single_grayscale_frame(tmp_path):
    p = _save(tmp_path / "g.png", np.full((70, 140), 128, dtype=np.uint8), mode="L")
    x = load_and_preprocess_images(str(p))
    assert x.shape == (1, 252, 518, 3)
    np.testing.assert_allclose(x, 128 / 255, atol=1e-6)


def test_errors(tmp_path):
    with pytest.raises(ValueError, match="no images"):
        load_and_preprocess_images([])
    with pytest.raises(ValueError, match="mode='squash' is unknown"):
        load_and_preprocess_images(FILES, mode="squash")
    txt = tmp_path / "notes.png"
    txt.write_text("not an image")
    missing = tmp_path / "missing.jpg"
    with pytest.raises(ImageLoadError, match="notes.png"):
        load_and_preprocess_images([FILES[0], txt])
    with pytest.raises(ImageLoadError) as e:
        load_and_preprocess_images([txt, missing])
    assert "notes.png" in str(e.value) and "missing.jpg" in str(e.value) and "2 files" in str(e.value)
    trunc = tmp_path / "trunc.png"
    trunc.write_bytes(FILES[1].read_bytes()[:2000])
    with pytest.raises(ImageLoadError, match="trunc.png"):
        load_and_preprocess_images([trunc])
    with pytest.raises(ImageLoadError, match="directory"):
        load_and_preprocess_images([tmp_path])


def test_listing(tmp_path):
    for name in ["b.png", "a.JPG", ".hidden.png", "readme.txt"]:
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "sub").mkdir()
    assert [p.name for p in list_images(tmp_path)] == ["a.JPG", "b.png"]
    paths, bundled = collect_image_paths([tmp_path, tmp_path / "readme.txt"])
    assert [p.name for p in paths] == ["a.JPG", "b.png", "readme.txt"] and not bundled


# ---------------------------------------------------------------- the preprocessing as a map of pixels

@pytest.mark.parametrize("mode,size", [("crop", (1036, 784)), ("crop", (600, 1300)), ("pad", (600, 1300)),
                                       ("pad", (1300, 601))])
def test_pixel_through_preprocessing_and_back(tmp_path, mode, size):
    """A red square centred on a known pixel of the original lands where to_processed says, and maps back."""
    from httm_jax.utils.preprocess import preprocess_transform, to_original, to_processed

    w0, h0 = size
    x0, y0 = int(w0 * 0.37), int(h0 * 0.61)
    img = np.zeros((h0, w0, 3), np.uint8)
    img[y0 - 6:y0 + 7, x0 - 6:x0 + 7, 0] = 255                   # 13 x 13, centred on (x0, y0)
    Image.fromarray(img).save(tmp_path / "a.png")
    out = load_and_preprocess_images([tmp_path / "a.png"], mode=mode)[0]
    t = preprocess_transform((w0, h0), mode, out.shape[:2])
    u, v = to_processed([x0, y0], t)
    ys, xs = np.nonzero((out[..., 0] > 0.5) & (out[..., 1] < 0.5))   # red, not the white padding
    assert abs(xs.mean() - u) < 0.6 and abs(ys.mean() - v) < 0.6, (xs.mean(), ys.mean(), u, v)
    np.testing.assert_allclose(to_original(to_processed([[x0, y0], [0, 0]], t), t), [[x0, y0], [0, 0]], atol=1e-9)


def test_transform_of_a_mixed_size_batch_and_its_steps():
    from httm_jax.utils.preprocess import (identity_transform, preprocess_steps, preprocess_transform,
                                           source_pixel_coords)

    t = preprocess_transform((1036, 56), "crop", (42, 518))     # resized to 518 x 28, padded into 518 x 42
    assert t.tolist() == [1036, 56, 518, 28, 0, 7]
    assert preprocess_steps(t, (42, 518)) == [
        {"op": "resize", "from_wh": [1036, 56], "to_wh": [518, 28], "filter": "bicubic"},
        {"op": "pad", "left_top": [0, 7], "to_wh": [518, 42], "value": "white"}]
    t = preprocess_transform((600, 1300), "crop", (518, 518))   # resized to 518 x 1120, centre-cropped
    assert t.tolist() == [600, 1300, 518, 1120, 0, -301]
    assert preprocess_steps(t, (518, 518))[1] == {"op": "crop", "box_xyxy": [0, 301, 518, 819]}
    assert preprocess_steps(identity_transform((28, 14)), (14, 28)) == []
    x, y, valid = source_pixel_coords((1036, 56), "crop", (42, 518))
    assert valid[7:35].all() and not valid[:7].any() and not valid[35:].any()
    np.testing.assert_allclose([x[7, 0], y[7, 0]], [0.5, 0.5])


def test_projection_of_a_known_point_at_both_resolutions():
    """Project X with the processed camera, map the pixel back: the original camera gives the same pixel."""
    from httm_jax.utils.preprocess import intrinsics_to_original, preprocess_transform, to_original

    for mode, size, hw in (("crop", (600, 1300), (518, 518)), ("pad", (1300, 601), (518, 518)),
                           ("crop", (1036, 56), (42, 518))):
        t = preprocess_transform(size, mode, hw)
        k = np.array([[400.0, 0, hw[1] / 2], [0, 410.0, hw[0] / 2], [0, 0, 1]])
        x = np.array([[0.3, -0.2, 2.0], [-0.5, 0.4, 3.0]])
        p = (k @ (x / x[:, 2:]).T).T[:, :2]
        k0 = intrinsics_to_original(k[None], t[None])[0]
        p0 = (k0 @ (x / x[:, 2:]).T).T[:, :2]
        np.testing.assert_allclose(p0, to_original(p, t), atol=1e-9)
        np.testing.assert_allclose([k0[0, 0] / k[0, 0], k0[1, 1] / k[1, 1]], [t[0] / t[2], t[1] / t[3]])


def test_an_image_too_elongated_names_its_file(tmp_path):
    from PIL import Image

    from httm_jax.utils.preprocess import load_and_preprocess_images

    Image.fromarray(np.zeros((10, 1000, 3), np.uint8)).save(tmp_path / "strip.png")
    with pytest.raises(ValueError, match=r"strip\.png \(1000x10 pixels\) is too elongated: .* crop it to at most "
                                         r"about 74:1"):
        load_and_preprocess_images([tmp_path / "strip.png"])

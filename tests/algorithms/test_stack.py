"""Folder loader: formats and scaling, and every bad input gives a typed error naming the file."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from algorithms.errors import (
    CorruptImageError,
    CountMismatchError,
    EmptyStackError,
    LightsError,
    SizeMismatchError,
    StackError,
)
from algorithms.lights import DistantLights, load_lights_txt, save_lights_txt
from algorithms.stack import load_stack, read_image

LIGHTS = np.array([[0.2, 0.1, 1.0], [-0.3, 0.2, 1.0], [0.1, -0.3, 1.0], [0.0, 0.0, 1.0]])


def write_png(path: Path, img: np.ndarray) -> None:
    assert cv2.imwrite(str(path), img)


def make_folder(tmp_path: Path, k: int = 4, shape=(12, 16), *, lights: bool = True, dtype=np.uint8) -> Path:
    rng = np.random.default_rng(0)
    top = np.iinfo(dtype).max
    for i in range(k):
        write_png(tmp_path / f"{i:02d}.png", rng.integers(0, top, shape, dtype=dtype))
    if lights:
        save_lights_txt(tmp_path / "lights.txt", DistantLights(LIGHTS[:k]))
    return tmp_path


def assert_names(exc_info, path: Path) -> None:
    """The error carries the offending file and says its name."""
    assert exc_info.value.path == path
    assert path.name in str(exc_info.value)


# --------------------------------------------------------------------------- good input


def test_loads_8_and_16_bit_linear_scaling(tmp_path):
    img8 = np.array([[0, 255], [51, 102]], np.uint8)
    img16 = np.array([[0, 65535], [13107, 26214]], np.uint16)
    write_png(tmp_path / "a.png", img8)
    write_png(tmp_path / "b.png", img16)
    np.testing.assert_allclose(read_image(tmp_path / "a.png"), [[0, 1], [0.2, 0.4]], atol=1e-6)
    np.testing.assert_allclose(read_image(tmp_path / "b.png"), [[0, 1], [0.2, 0.4]], atol=1e-6)
    tifffile.imwrite(tmp_path / "c.tif", img16)
    np.testing.assert_allclose(read_image(tmp_path / "c.tif"), [[0, 1], [0.2, 0.4]], atol=1e-6)


def test_colour_is_mean_of_rgb_or_kept(tmp_path):
    bgr = np.zeros((2, 3, 3), np.uint8)
    bgr[..., 0], bgr[..., 1], bgr[..., 2] = 30, 60, 210  # B, G, R
    write_png(tmp_path / "c.png", bgr)
    np.testing.assert_allclose(read_image(tmp_path / "c.png"), 100 / 255, atol=1e-6)
    rgb = read_image(tmp_path / "c.png", colour=True)
    np.testing.assert_allclose(rgb[0, 0], np.array([210, 60, 30]) / 255, atol=1e-6)


def test_folder_with_lights_mask_dark(tmp_path):
    folder = make_folder(tmp_path)
    mask = np.zeros((12, 16), np.uint8)
    mask[2:8, 3:9] = 255
    write_png(folder / "mask.png", mask)
    write_png(folder / "dark.png", np.full((12, 16), 10, np.uint8))
    stack = load_stack(folder)
    assert stack.k == 4 and stack.shape == (12, 16)
    assert stack.mask.sum() == 36
    raw = read_image(folder / "01.png")
    np.testing.assert_allclose(stack.frames[1], np.maximum(raw - 10 / 255, 0), atol=1e-6)
    np.testing.assert_allclose(stack.lights.directions, LIGHTS / np.linalg.norm(LIGHTS, axis=1, keepdims=True), atol=1e-6)
    assert stack.meta["files"] == ["00.png", "01.png", "02.png", "03.png"]


def test_lights_txt_layouts_and_intensity_round_trip(tmp_path):
    p = tmp_path / "l.txt"
    p.write_text("# comment\n3\n0 0 1\n0.5 0 1  # trailing\n\n0 0.5 1\n")
    assert load_lights_txt(p).k == 3
    p.write_text("0 0 1 1.0\n0.5 0 1 0.5\n0 0.5 1 0.25\n")
    np.testing.assert_allclose(load_lights_txt(p).intensities, [1, 0.5, 0.25])
    lights = DistantLights(LIGHTS[:3], np.array([1.0, 0.5, 0.8]))
    save_lights_txt(p, lights)
    back = load_lights_txt(p)
    np.testing.assert_allclose(back.directions, lights.directions, atol=1e-5)
    np.testing.assert_allclose(back.intensities, lights.intensities, atol=1e-5)


# --------------------------------------------------------------------------- bad input


def test_empty_folder(tmp_path):
    with pytest.raises(EmptyStackError) as e:
        load_stack(tmp_path)
    assert_names(e, tmp_path)
    write_png(tmp_path / "mask.png", np.ones((4, 4), np.uint8))  # a mask alone is no stack
    with pytest.raises(EmptyStackError):
        load_stack(tmp_path)
    with pytest.raises(EmptyStackError) as e:
        load_stack(tmp_path / "missing")
    assert_names(e, tmp_path / "missing")


def test_count_mismatch_names_the_light_file(tmp_path):
    folder = make_folder(tmp_path, k=3, lights=False)
    save_lights_txt(folder / "lights.txt", DistantLights(LIGHTS))
    with pytest.raises(CountMismatchError) as e:
        load_stack(folder)
    assert_names(e, folder / "lights.txt")
    assert "4 light vectors for 3 images" in str(e.value)


def test_uw_psm_header_count_disagrees(tmp_path):
    folder = make_folder(tmp_path, k=3, lights=False)
    (folder / "lights.txt").write_text("4\n0 0 1\n0.1 0 1\n0 0.1 1\n")
    with pytest.raises(LightsError) as e:
        load_stack(folder)
    assert_names(e, folder / "lights.txt")


def test_size_mismatch_names_the_image(tmp_path):
    folder = make_folder(tmp_path)
    write_png(folder / "02.png", np.zeros((12, 15), np.uint8))
    with pytest.raises(SizeMismatchError) as e:
        load_stack(folder)
    assert_names(e, folder / "02.png")


def test_mask_and_dark_size_mismatch(tmp_path):
    folder = make_folder(tmp_path)
    write_png(folder / "mask.png", np.ones((5, 5), np.uint8))
    with pytest.raises(SizeMismatchError) as e:
        load_stack(folder)
    assert_names(e, folder / "mask.png")
    (folder / "mask.png").unlink()
    write_png(folder / "dark.png", np.ones((5, 5), np.uint8))
    with pytest.raises(SizeMismatchError) as e:
        load_stack(folder)
    assert_names(e, folder / "dark.png")


def test_empty_mask(tmp_path):
    folder = make_folder(tmp_path)
    write_png(folder / "mask.png", np.zeros((12, 16), np.uint8))
    with pytest.raises(StackError) as e:
        load_stack(folder)
    assert_names(e, folder / "mask.png")


@pytest.mark.parametrize("content", [b"", b"not a png at all", b"\x89PNG\r\n\x1a\n\x00\x00garbage"])
def test_corrupt_image_names_the_file(tmp_path, content):
    folder = make_folder(tmp_path)
    (folder / "01.png").write_bytes(content)
    with pytest.raises(CorruptImageError) as e:
        load_stack(folder)
    assert_names(e, folder / "01.png")


@pytest.mark.parametrize("colour", [False, True])
def test_first_png_frame_decoded_beside_the_others_is_the_file(tmp_path, colour):
    """The stack's size comes from the first PNG's header, so its frame is decoded by the pool: the stack is
    still every file's pixels (grey, RGB, 8 and 16 bit mixed), and a first file whose data is broken names it."""
    rng = np.random.default_rng(1)
    folder = make_folder(tmp_path, k=4, dtype=np.uint16)
    write_png(folder / "00.png", rng.integers(0, 256, (12, 16, 3), dtype=np.uint8))  # colour first
    stack = load_stack(folder, colour=colour)
    assert stack.frames.shape == (4, 12, 16) + ((3,) if colour else ())
    for i in range(4):
        assert np.array_equal(stack.frames[i], read_image(folder / f"{i:02d}.png", colour=colour))
    head = (folder / "00.png").read_bytes()[:40]  # the signature and a whole IHDR, then no pixels
    (folder / "00.png").write_bytes(head)
    with pytest.raises(CorruptImageError) as e:
        load_stack(folder)
    assert_names(e, folder / "00.png")


def test_corrupt_tiff_names_the_file(tmp_path):
    (tmp_path / "00.tif").write_bytes(b"II*\x00broken")
    with pytest.raises(CorruptImageError) as e:
        load_stack(tmp_path)
    assert_names(e, tmp_path / "00.tif")


@pytest.mark.parametrize(
    "text, reason",
    [
        ("0 0 1\nnan 0 1\n0 0.1 1\n0.1 0.1 1\n", "non-finite"),
        ("0 0 1\ninf 0 1\n0 0.1 1\n0.1 0.1 1\n", "non-finite"),
        ("0 0 1\n0 0 0\n0 0.1 1\n0.1 0.1 1\n", "zero-length"),
        ("0 0 1\n0 x 1\n0 0.1 1\n0.1 0.1 1\n", "not numbers"),
        ("0 0 1\n0 1\n0 0.1 1\n0.1 0.1 1\n", "3 (x y z) or 4"),
        ("0 0 1 1\n0.1 0 1 -1\n0 0.1 1 1\n0.1 0.1 1 1\n", "intensities"),
        ("# nothing\n", "no vectors"),
    ],
)
def test_bad_light_vectors_name_the_file(tmp_path, text, reason):
    folder = make_folder(tmp_path, lights=False)
    (folder / "lights.txt").write_text(text)
    with pytest.raises(LightsError) as e:
        load_stack(folder)
    assert_names(e, folder / "lights.txt")
    assert reason in str(e.value)


def test_explicit_lights_file_errors_name_it(tmp_path):
    folder = make_folder(tmp_path, lights=False)
    other = tmp_path / "elsewhere.txt"
    other.write_text("0 0 1\n")
    with pytest.raises(CountMismatchError) as e:
        load_stack(folder, lights=other)
    assert_names(e, other)
    with pytest.raises(LightsError) as e:
        load_stack(folder, lights=tmp_path / "absent.txt")
    assert_names(e, tmp_path / "absent.txt")


def test_bad_meta_json(tmp_path):
    folder = make_folder(tmp_path)
    (folder / "meta.json").write_text("{not json")
    with pytest.raises(StackError) as e:
        load_stack(folder)
    assert_names(e, folder / "meta.json")
    (folder / "meta.json").write_text("[1, 2]")
    with pytest.raises(StackError) as e:
        load_stack(folder)
    assert_names(e, folder / "meta.json")


@pytest.mark.parametrize(
    "model, error, reason",
    [
        ({"kind": "distant", "directions": [[0, 0, 1], [0, 0, 0], [1, 0, 1], [0, 1, 1]]}, LightsError, "zero-length"),
        ({"kind": "distant", "directions": [[0, 0, 1], [float("nan"), 0, 1], [1, 0, 1], [0, 1, 1]]}, LightsError, "non-finite"),
        ({"kind": "distant"}, LightsError, "not a valid light model"),
        ({"kind": "near", "positions_mm": [[0, 0, 1]] * 4}, LightsError, "not a valid light model"),
        ({"kind": "laser"}, LightsError, "unknown light model kind"),
        ({"kind": "distant", "directions": [[0, 0, 1]] * 3}, CountMismatchError, "3 lights for 4 images"),
    ],
)
def test_bad_light_model_in_meta_json_names_it(tmp_path, model, error, reason):
    import json

    folder = make_folder(tmp_path, lights=False)
    (folder / "meta.json").write_text(json.dumps({"lights": model}))
    with pytest.raises(error) as e:
        load_stack(folder)
    assert_names(e, folder / "meta.json")
    assert reason in str(e.value)

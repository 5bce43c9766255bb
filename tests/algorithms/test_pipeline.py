"""``algorithms.pipeline.run``: the per-stage progress hook and the artifact list it offers."""

from __future__ import annotations

import io

import numpy as np
import pytest

from algorithms.pipeline import STAGES, Options, run
from algorithms.render import lambertian_sphere, rig_lights


@pytest.fixture(scope="module")
def sphere():
    return lambertian_sphere(48, rig_lights("distant12", (48, 48), 0.1))


def _stages(stack, options):
    seen: list[str] = []
    result = run(stack, options, progress=seen.append)
    return seen, result


def test_progress_announces_each_stage_once_in_order(sphere):
    seen, result = _stages(sphere.stack, Options(methods=("l2", "robust"), foil=True, foil_method="stack"))
    assert seen == ["solve", "depth", "foil", "verdict", "views"]
    assert [s for s in STAGES if s in seen] == seen  # the documented order
    assert {"solve", "depth", "foil", "pipeline"} <= set(result.report["timings"])


def test_progress_skips_stages_not_asked_for(sphere):
    seen, _ = _stages(sphere.stack, Options(methods=("l2",), depth=False, gif=False))
    assert seen == ["solve", "verdict", "views"]
    seen, result = _stages(sphere.stack, Options(methods=("l2",), outputs=("normal",)))
    assert seen == ["solve", "verdict", "views"]  # depth=True but no depth output wanted
    assert set(result.artifacts) == {"normal-l2.png", "report.json"}
    seen, result = _stages(sphere.stack, Options(methods=("l2",), outputs=()))
    assert seen == ["solve", "verdict"] and set(result.artifacts) == {"report.json"}


def test_progress_error_aborts_the_run(sphere):
    def boom(stage: str) -> None:
        if stage == "depth":
            raise RuntimeError("stop at depth")

    with pytest.raises(RuntimeError, match="stop at depth"):
        run(sphere.stack, Options(methods=("l2",)), progress=boom)


def test_artifact_list_is_every_kind_for_every_method(sphere):
    _, result = _stages(sphere.stack, Options(methods=("l2", "robust"), foil=True, foil_method="stack"))
    per_method = ["normal-{}.png", "normal-{}.npy", "sobel-{}.png", "curvature-{}.png", "depth-{}.png",
                  "depth-{}.npy", "relief-{}.png"]
    expected = {n.format(m) for m in ("l2", "robust") for n in per_method}
    expected |= {"albedo.png", "stack.gif", "foil-mask.png", "foil-overlay.png", "report.json"}
    assert set(result.artifacts) == expected
    for art in result.artifacts.values():
        assert art.nbytes > 0 and art.media_type
    assert result.report["stats"]["robust"]["depth_range"] > 0
    assert np.isfinite(result.report["stats"]["l2"]["slope_deg_mean"])


def test_views_encoded_in_the_background_are_the_views(sphere):
    """Views are encoded after run returns (fast zlib); their bytes decode to the view arrays; threads exit."""
    import io
    import pickle
    import threading

    import cv2

    from algorithms import views

    def encoders() -> list[threading.Thread]:
        return [t for t in threading.enumerate() if t.name.startswith("relief-encode")]

    result = run(sphere.stack, Options(methods=("l2",), gif=False))
    assert result.artifacts["report.json"].ready
    normals = np.load(io.BytesIO(result.artifacts["normal-l2.npy"].data))
    valid = normals.any(axis=2)
    png = cv2.imdecode(np.frombuffer(result.artifacts["normal-l2.png"].data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(png[..., ::-1], views.normal_rgb(normals, mask=valid))
    sobel = cv2.imdecode(np.frombuffer(result.artifacts["sobel-l2.png"].data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(sobel, views.sobel_view(normals, mask=valid))
    copy = pickle.loads(pickle.dumps(result))  # waits for every encode
    assert all(a.ready for a in result.artifacts.values())
    assert {n: a.data for n, a in copy.artifacts.items()} == {n: a.data for n, a in result.artifacts.items()}
    for t in encoders():
        t.join(timeout=10)
    assert not encoders()

    def stop_at_depth(stage: str) -> None:  # views are queued by then, never started
        if stage == "depth":
            raise RuntimeError("stop")

    with pytest.raises(RuntimeError, match="stop"):
        run(sphere.stack, Options(methods=("l2",)), progress=stop_at_depth)
    assert not encoders()


@pytest.mark.parametrize("method", ["stack", "auto"])
def test_foil_beside_the_solve_reports_what_the_foil_functions_give(method):
    """The foil extraction runs on its own thread while the normals are solved; the report is the one
    the foil functions give with the solved normals, the depth integrated from them (the normals are not
    integrated again) and the outline support (``foil_extract``: the extraction's own time)."""
    from algorithms.foil import extract_foil, foil_misalignment
    from algorithms.integrate import depth_from_normals
    from algorithms.normals import solve
    from algorithms.render import carton

    scene = carton(128, rig="ring24", foil_shape="rect", foil_offset_mm=(0.3, 0.0), seed=2, noise_sigma=0.002,
                   bits=12)
    result = run(scene.stack, Options(methods=("l2",), foil=True, foil_method=method, gif=False))
    solved = solve(scene.stack, "l2")
    normals, ps = solved.normals, scene.stack.pixel_size_mm
    depth = depth_from_normals(normals, mask=scene.stack.solve_mask() & (solved.albedo > 0), pixel_size_mm=ps)
    fres = extract_foil(scene.stack, method=method, normals=normals)
    mis = foil_misalignment(fres.mask if fres.coverage is None else fres.coverage, normals, pixel_size_mm=ps,
                            depth=depth, support=fres.support)
    foil_report = result.report["foil"]
    assert foil_report["area_px"] == fres.area_px > 0
    assert foil_report["misalignment"] == pytest.approx(mis.to_dict())
    assert foil_report["verdict"] == fres.verdict
    assert {"foil", "foil_extract"} <= set(result.report["timings"])


def test_write_artifacts_writes_each_artifact_as_its_encode_finishes(sphere, tmp_path):
    from algorithms.pipeline import write_artifacts

    result = run(sphere.stack, Options(methods=("l2",), foil=True, foil_method="stack"))
    write_artifacts(result.artifacts, tmp_path / "out")
    written = {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()}
    assert written == {name: art.data for name, art in result.artifacts.items()}  # no temporary file left
    (tmp_path / "file").write_text("x")
    with pytest.raises(OSError):
        write_artifacts(result.artifacts, tmp_path / "file")


def test_a_failed_view_encode_is_raised_where_it_is_read(sphere, monkeypatch, tmp_path):
    from algorithms import views
    from algorithms.pipeline import write_artifacts

    def broken(*args, **kwargs):
        raise MemoryError("no room for the Sobel view")

    monkeypatch.setattr(views, "sobel_view", broken)
    result = run(sphere.stack, Options(methods=("l2",), gif=False))
    assert result.artifacts["normal-l2.png"].data[:4] == b"\x89PNG"  # the others are encoded
    with pytest.raises(MemoryError, match="Sobel"):
        result.artifacts["sobel-l2.png"].data  # noqa: B018
    with pytest.raises(MemoryError, match="Sobel"):
        write_artifacts(result.artifacts, tmp_path / "out")


def test_feed_of_frames_as_they_land_gives_the_same_result():
    """A :class:`StackFeed` (a capture's frames summed as they land) finishes the l2 solve from its sums; the
    report and normals are those of the run from the frames. A feed made for other lights is not used."""
    from algorithms.pipeline import StackFeed

    scene = lambertian_sphere(40, rig_lights("ring24", (40, 40), 0.5))
    options = Options(methods=("l2",), gif=False, foil=True, foil_method="stack")
    feed = StackFeed(options, scene.stack.lights, scene.stack.shape)
    assert set(feed.streams) == {"l2"} and feed.foil_stats is not None
    for frame in scene.stack.frames:
        feed.add(frame)
    fed, plain = run(scene.stack, options, feed=feed), run(scene.stack, options)
    assert fed.report["stats"]["l2"]["streamed"] and "streamed" not in plain.report["stats"]["l2"]
    assert "streamed" not in run(scene.stack, options, feed=feed).report["stats"]["l2"]  # used once
    for key in ("valid_pixels", "slope_deg_mean", "depth_range"):
        assert fed.report["stats"]["l2"][key] == pytest.approx(plain.report["stats"]["l2"][key], rel=1e-4)
    got, want = (np.load(io.BytesIO(r.artifacts["normal-l2.npy"].data)) for r in (fed, plain))
    np.testing.assert_allclose(got, want, atol=1e-5)
    for r in (fed, plain):
        r.report["foil"]["stats"].pop("seconds")
    assert fed.report["foil"] == plain.report["foil"]
    other = StackFeed(options, rig_lights("ring24", (40, 40), 0.4), (40, 40))
    for frame in scene.stack.frames:
        other.add(frame)
    assert "streamed" not in run(scene.stack, options, feed=other).report["stats"]["l2"]
    none = StackFeed(Options(methods=("robust",), foil=True, foil_method="auto"), scene.stack.lights, (40, 40))
    assert none.streams == {} and none.foil_stats is None
    assert feed.finite and none.finite
    none.add(np.full((40, 40), np.nan, np.float32))  # frames found finite as they land: a NaN says so
    assert not none.finite
    inf = StackFeed(options, scene.stack.lights, scene.stack.shape)  # with the l2 stream: its sum of squares
    frame = scene.stack.frames[0].copy()
    frame[3, 4] = -np.inf
    inf.add(frame)
    assert not inf.finite


def test_a_stack_found_finite_frame_by_frame_skips_its_check_but_not_a_replace():
    import dataclasses

    from algorithms.errors import StackError
    from algorithms.stack import ImageStack

    frames = np.ones((3, 4, 5), np.float32)
    frames[1, 2, 3] = np.inf
    with pytest.raises(StackError, match="NaN or infinite"):
        ImageStack(frames)
    stack = ImageStack(frames, finite=True)  # the caller's word (the station worker's feed)
    with pytest.raises(StackError, match="NaN or infinite"):
        dataclasses.replace(stack, meta={"x": 1})


@pytest.mark.parametrize("n", [1, 2, 7, 1000])
def test_percentile_by_one_partition_is_numpys(n):
    from algorithms.pipeline import _percentile

    a = np.random.default_rng(n).normal(size=n).astype(np.float32)
    for q in (0.0, 5.0, 50.0, 95.0, 100.0):
        assert _percentile(a.copy(), q) == pytest.approx(float(np.percentile(a, q)), rel=1e-6, abs=1e-6)

"""``algorithms.pipeline.run``: the per-stage progress hook and the artifact list it offers."""

from __future__ import annotations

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
    assert seen == ["solve", "views", "depth", "foil", "verdict"]
    assert [s for s in STAGES if s in seen] == seen  # the documented order
    assert {"solve", "views", "depth", "foil", "pipeline"} <= set(result.report["timings"])


def test_progress_skips_stages_not_asked_for(sphere):
    seen, _ = _stages(sphere.stack, Options(methods=("l2",), depth=False, gif=False))
    assert seen == ["solve", "views", "verdict"]
    seen, _ = _stages(sphere.stack, Options(methods=("l2",), outputs=("normal",)))
    assert seen == ["solve", "views", "verdict"]  # depth=True but no depth output wanted


def test_progress_error_aborts_the_run(sphere):
    def boom(stage: str) -> None:
        if stage == "views":
            raise RuntimeError("stop at views")

    with pytest.raises(RuntimeError, match="stop at views"):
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
    """Fast-zlib PNGs from the encode threads decode to exactly the view arrays; no encode thread outlives run."""
    import io
    import threading

    import cv2

    from algorithms import views

    result = run(sphere.stack, Options(methods=("l2",), gif=False))
    normals = np.load(io.BytesIO(result.artifacts["normal-l2.npy"].data))
    valid = normals.any(axis=2)
    png = cv2.imdecode(np.frombuffer(result.artifacts["normal-l2.png"].data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(png[..., ::-1], views.normal_rgb(normals, mask=valid))
    sobel = cv2.imdecode(np.frombuffer(result.artifacts["sobel-l2.png"].data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(sobel, views.sobel_view(normals, mask=valid))
    assert result.report["timings"]["views"] > 0 and "views_wait" in result.report["timings"]
    assert not [t for t in threading.enumerate() if t.name.startswith("relief-encode")]
    def stop_at_depth(stage: str) -> None:  # views are queued by then
        if stage == "depth":
            raise RuntimeError("stop")

    with pytest.raises(RuntimeError, match="stop"):
        run(sphere.stack, Options(methods=("l2",)), progress=stop_at_depth)
    assert not [t for t in threading.enumerate() if t.name.startswith("relief-encode")]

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

"""The glint light-geometry check under near-field lights (issue #15): the normal equations built from the rig's
plane geometry (float32 sgemms) keep the same glints, and give the same mask, as the explicit per-pixel light
vectors (float64)."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms import foil
from algorithms.lights import NearFieldLights
from algorithms.normals import solve
from algorithms.render import carton

OFFSET = (0.30, 0.0)  # mm, x right, y up


@pytest.fixture(scope="module")
def ring():
    return carton(192, rig="ring24", foil_shape="ring", foil_offset_mm=OFFSET, seed=3, noise_sigma=0.002, bits=12)


def _glints(stack):
    frames = stack.grey()
    mx, diffuse = foil._frame_stats(frames, 2)
    glint = (mx - diffuse) > 3 * np.maximum(diffuse, 1e-3)
    return frames, diffuse, glint, np.nonzero(glint)


def _anisotropic(lights: NearFieldLights) -> NearFieldLights:
    """The same rig with LEDs of ``cos^1.5`` emission about their axes (the ``mu != 0`` factors)."""
    return NearFieldLights(lights.positions_mm, lights.working_distance_mm, lights.pixel_size_mm,
                           lights.intensities, np.full(lights.k, 1.5), lights.axes)


@pytest.mark.parametrize("anisotropic", [False, True])
@pytest.mark.parametrize("geometry", ["refit", "normals"])
def test_plane_geometry_path_keeps_the_glints_of_the_light_vectors(ring, geometry, anisotropic):
    frames, diffuse, glint, pts = _glints(ring.stack)
    lights = _anisotropic(ring.stack.lights) if anisotropic else ring.stack.lights
    normals = _halfway(ring) if geometry == "normals" else None
    ref = foil._glint_geometry(frames, diffuse, glint.copy(), lights, normals, geometry, 3.0, 20.0, points=pts,
                               near_field=False)
    g = glint.copy()
    fast = foil._glint_geometry(frames, diffuse, g, lights, normals, geometry, 3.0, 20.0, points=pts)
    assert pts[0].size > 100 and 0 < ref.sum() < ref.size  # the check keeps some glints and drops others
    assert np.array_equal(fast, ref)
    assert np.array_equal(g, glint & ~_dropped(glint.shape, pts, ref))


def _halfway(sc):
    """Half-way between the true normals and the l2 map (pulled towards the glinting lights, which the check
    would reject almost entirely): a map the check keeps some glints of and drops others."""
    n = sc.normals + solve(sc.stack, "l2").normals
    return n / np.linalg.norm(n, axis=2, keepdims=True)


def _dropped(shape, pts, ok):
    out = np.zeros(shape, bool)
    out[pts[0][~ok], pts[1][~ok]] = True
    return out


def test_plane_geometry_path_gives_the_mask_of_the_light_vectors(ring, monkeypatch):
    fast = foil.extract_foil(ring.stack, method="stack")
    explicit = foil._glint_geometry

    def reference(*args, **kw):
        return explicit(*args, **kw, near_field=False)

    monkeypatch.setattr(foil, "_glint_geometry", reference)
    ref = foil.extract_foil(ring.stack, method="stack")
    fast.stats.pop("seconds"), ref.stats.pop("seconds")
    assert ref.stats["glints_geometry_rejected"] > 0 and fast.stats == ref.stats
    assert np.array_equal(fast.mask, ref.mask) and foil.iou(fast.mask, ring.foil_mask) >= 0.8

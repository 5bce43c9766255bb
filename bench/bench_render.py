"""Render speed of the synthetic scenes: ``python -m bench render [--quick]``.

Rows: one carton per rig (specular lobe + cast shadows, the defaults) and the
spheres; ``s`` is the median wall time of one full render, ``peak_mb`` the
peak traced allocation (frames included).
"""

from __future__ import annotations

from bench._util import measure


def run(quick: bool) -> list[dict]:
    from algorithms.render import carton, chrome_sphere, lambertian_sphere

    size = 256 if quick else 1024
    repeat = 1 if quick else 3
    rows = []
    cases = [(f"carton {rig}", (lambda rig=rig: carton(size, rig=rig))) for rig in ("ring24", "quad4", "scanner4", "distant24")]
    cases += [
        ("carton ring24, no shadows", lambda: carton(size, rig="ring24", cast_shadows=False)),
        ("lambertian_sphere distant12", lambda: lambertian_sphere(size)),
        ("chrome_sphere distant12", lambda: chrome_sphere(size)),
    ]
    for name, fn in cases:
        m = measure(fn, repeat=repeat, warmup=0 if quick else 1)
        rows.append({"scene": name, "size": size, "s": m["median_s"], "peak_mb": m["peak_bytes"] / 2**20})
    return rows

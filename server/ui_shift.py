"""The shift at a glance: counters, yield, parts per minute and trend charts (server-rendered SVG).

The charts are inline SVG drawn here (no script, no build step, no image
requests), sized by a ``viewBox`` so they scale to the panel: a 1366 x 768
panel shows the three side by side at about 430 px each, a phone one under
the other. Each chart plots the last :data:`TREND_PARTS` finished
inspections, oldest left, with its limit as a dashed line labelled in words;
a point beyond its limit is drawn as a cross instead of a dot (shape, not
colour alone) and the chart's caption counts them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache
from html import escape

from server.shift import COUNTS, TREND_PARTS, Part

__all__ = ["TREND_PARTS", "PPM_WINDOW_S", "Trend", "trends", "parts_per_minute", "chart_svg", "shift_fragment"]

#: Window (s) over which parts per minute are counted.
PPM_WINDOW_S = 300.0

_W, _H, _L, _R, _T, _B = 480, 200, 60, 10, 16, 34  # viewBox size and plot margins (left, right, top, bottom)

_LABELS = {"pass": "PASS", "fail": "FAIL", "no_verdict": "NO VERDICT", "error": "ERROR"}


def _e(v) -> str:
    return escape("" if v is None else str(v))


@dataclass(frozen=True)
class Trend:
    """One chart's series: ``values`` oldest first (``None`` = not measured), the limit and its sense."""

    key: str
    title: str
    unit: str
    values: tuple[float | None, ...]
    limit: float | None = None
    limit_is_max: bool = True

    def beyond(self, v: float | None) -> bool:
        """Whether ``v`` breaks the limit (over a maximum, under a minimum)."""
        if v is None or self.limit is None:
            return False
        return v > self.limit if self.limit_is_max else v < self.limit


def trends(parts: list[Part]) -> list[Trend]:
    """Misalignment (mm, limit: the newest part's ``max_foil_misalignment_mm``), processing time (s) and
    valid-pixel fraction (%, limit ``min_valid_fraction``) of ``parts``, oldest first
    (:meth:`server.shift.Shift.recent`)."""
    parts = parts[-TREND_PARTS:]
    newest = parts[-1] if parts else None
    lim_valid = newest.valid_limit if newest else None
    return [Trend("misalignment", "foil misalignment", "mm", tuple(p.misalignment_mm for p in parts),
                  newest.misalignment_limit if newest else None, True),
            Trend("processing", "processing time", "s", tuple(p.process_s for p in parts)),
            Trend("valid", "valid pixels", "%", tuple(None if p.valid_fraction is None else 100 * p.valid_fraction
                                                      for p in parts),
                  None if lim_valid is None else 100 * lim_valid, False)]


def parts_per_minute(parts: list[Part], started_at: float, now: float | None = None) -> float | None:
    """Inspections finished per minute over the last :data:`PPM_WINDOW_S` (or since the shift started,
    when that is shorter); ``None`` in the first 10 s of a shift."""
    now = time.time() if now is None else now
    window = min(PPM_WINDOW_S, now - started_at)
    if window < 10:
        return None
    n = sum(1 for p in parts if p.finished_at is not None and now - window <= p.finished_at <= now)
    return 60.0 * n / window


def _fmt(v: float) -> str:
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def chart_svg(t: Trend) -> str:
    """An inline SVG line chart of ``t`` with its limit line; readable at 400-600 px wide."""
    vals = [v for v in t.values if v is not None]
    n = len(t.values)
    if not vals:
        lim = "" if t.limit is None else f" (limit {'max' if t.limit_is_max else 'min'} {_fmt(t.limit)} {_e(t.unit)})"
        return (f'<svg class="chart" viewBox="0 0 {_W} {_H}" role="img" aria-label="{_e(t.title)}: no data">'
                f'<text x="{_W / 2}" y="{_H / 2}" text-anchor="middle" class="empty">not measured yet{lim}</text></svg>')
    lo, hi = min(vals + ([t.limit] if t.limit is not None else [])), max(vals + ([t.limit] if t.limit is not None else []))
    lo = min(lo, 0.0) if t.unit != "%" else min(lo, 90.0 if lo >= 90 else lo)
    hi = hi + (hi - lo) * 0.08 or 1.0
    pw, ph = _W - _L - _R, _H - _T - _B
    x = lambda i: _L + (pw * i / (n - 1) if n > 1 else pw / 2)  # noqa: E731
    y = lambda v: _T + ph * (1 - (v - lo) / (hi - lo if hi > lo else 1))  # noqa: E731
    line = " ".join(f"{x(i):.1f},{y(v):.1f}" for i, v in enumerate(t.values) if v is not None)
    marks = []
    for i, v in enumerate(t.values):
        if v is None:
            continue
        if t.beyond(v):
            cx, cy = x(i), y(v)
            marks.append(f'<path class="over" d="M{cx - 5:.1f},{cy - 5:.1f}L{cx + 5:.1f},{cy + 5:.1f}'
                         f'M{cx - 5:.1f},{cy + 5:.1f}L{cx + 5:.1f},{cy - 5:.1f}"/>')
        elif n <= 60:
            marks.append(f'<circle class="pt" cx="{x(i):.1f}" cy="{y(v):.1f}" r="3"/>')
    limit = ""
    if t.limit is not None:
        ly = y(t.limit)
        word = "max" if t.limit_is_max else "min"
        limit = (f'<line class="limit" x1="{_L}" x2="{_W - _R}" y1="{ly:.1f}" y2="{ly:.1f}"/>'
                 f'<text class="limit-label" x="{_W - _R - 4}" y="{ly - 5:.1f}" text-anchor="end">'
                 f'limit {word} {_fmt(t.limit)} {_e(t.unit)}</text>')
    axis = (f'<line class="axis" x1="{_L}" x2="{_L}" y1="{_T}" y2="{_T + ph}"/>'
            f'<line class="axis" x1="{_L}" x2="{_W - _R}" y1="{_T + ph}" y2="{_T + ph}"/>'
            f'<text x="{_L - 6}" y="{_T + 12}" text-anchor="end">{_fmt(hi)}</text>'
            f'<text x="{_L - 6}" y="{_T + ph}" text-anchor="end">{_fmt(lo)}</text>'
            f'<text x="{_L}" y="{_H - 8}">{n} part{"s" if n != 1 else ""} ago</text>'
            f'<text x="{_W - _R}" y="{_H - 8}" text-anchor="end">latest</text>')
    label = f"{t.title} of the last {n} parts, {_fmt(vals[-1])} {t.unit} latest"
    return (f'<svg class="chart" viewBox="0 0 {_W} {_H}" role="img" aria-label="{_e(label)}">{axis}{limit}'
            f'<polyline class="series" points="{line}"/>{"".join(marks)}</svg>')


@lru_cache(maxsize=8)
def _figure(t: Trend) -> str:
    """One chart with its caption; kept for the same series (a page load between two parts draws nothing)."""
    vals = [v for v in t.values if v is not None]
    latest = f"{_fmt(vals[-1])} {_e(t.unit)}" if vals else "–"
    over = sum(t.beyond(v) for v in t.values)
    beyond = (f' · <strong>{over} {"over" if t.limit_is_max else "under"} the limit</strong> (×)'
              if t.limit is not None else "")
    return (f'<figure class="trend" data-trend="{_e(t.key)}"><figcaption>{_e(t.title)} ({_e(t.unit)}):'
            f' latest {latest}{beyond}</figcaption>{chart_svg(t)}</figure>')


def shift_fragment(snap: dict, parts: list[Part], now: float | None = None) -> str:
    """The shift panel: counters in words and numbers, yield, parts/min, the reset form, three trend charts.

    ``snap`` is :meth:`server.shift.Shift.snapshot`; ``parts`` the last
    finished inspections, oldest first (:meth:`server.shift.Shift.recent`).
    The reset form posts the API token with it (``/ui/shift/reset``), so it
    works without JavaScript and never relies on a cookie.
    """
    counts = snap["counts"]
    tiles = "".join(f'<div class="count {k}"><span class="n">{counts[k]}</span> <span class="w">{_LABELS[k]}</span></div>'
                    for k in COUNTS)
    y = snap["yield"]
    ppm = parts_per_minute(parts, snap["started_at"], now)
    started = time.strftime("%H:%M", time.localtime(snap["started_at"]))
    rates = (f'<div class="count yield"><span class="n">{"–" if y is None else f"{100 * y:.1f} %"}</span>'
             f' <span class="w">yield</span></div>'
             f'<div class="count ppm"><span class="n">{"–" if ppm is None else f"{ppm:.1f}"}</span>'
             f' <span class="w">parts/min</span></div>')
    form = ('<form class="reset" method="post" action="/ui/shift/reset">'
            '<label>API token <input type="password" name="token" autocomplete="current-password" required></label>'
            ' <button type="submit">reset shift</button></form>')
    charts = "".join(_figure(t) for t in trends(parts))
    return (f'<section class="shift"><h2>Shift <small>since {_e(started)}, {snap["parts"]} parts</small></h2>'
            f'<div class="counts">{tiles}{rates}</div><div class="trends">{charts}</div>{form}</section>')

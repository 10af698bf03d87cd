"""Small server-side charts as inline SVG for the dashboard: a histogram and a line chart, each
with tick values on both axes.

The page needs no charting library and no build step: a chart is a few dozen SVG elements
rendered with the HTML fragment that shows it.
"""

from __future__ import annotations

import math
from html import escape

import numpy as np

W, H, PAD = 420, 190, 40
TICKS = 5  # tick values per axis


def _step(lo: float, hi: float, n: int = TICKS, whole: bool = False) -> float:
    """The tick step for about ``n`` round values over [lo, hi]: 1, 2 or 5 times a power of ten (at
    least 1 where the values are counts, ``whole``)."""
    raw = max(hi - lo, 1e-9) / max(n - 1, 1)
    power = 10 ** np.floor(np.log10(raw))
    step = next(m * power for m in (1, 2, 5, 10) if m * power >= raw)
    return max(step, 1.0) if whole else step


def _nice(lo: float, hi: float, n: int = TICKS, whole: bool = False) -> tuple[list[float], int]:
    """About ``n`` round tick values covering [lo, hi] (steps of 1, 2 or 5 times a power of ten; whole
    numbers where ``whole``), and the decimals that write them all alike."""
    step = _step(lo, hi, n, whole)
    first = np.ceil(lo / step - 1e-9) * step
    decimals = max(0, int(-np.floor(np.log10(step) + 1e-9)))
    return [float(v) + 0.0 for v in np.arange(first, hi + step * 1e-6, step)], decimals  # + 0.0: no "-0"


def _axes(x0: float, x1: float, y0: float, y1: float, px, whole_y: bool = False) -> str:
    """Tick marks and values on both axes (whole numbers on y where ``whole_y``); ``px(x, y)`` maps data to pixels."""
    out = ""
    xs, dx = _nice(x0, x1)
    for v in xs:
        a, _ = px(v, y0)
        out += (f'<line x1="{a:.1f}" y1="{H - PAD}" x2="{a:.1f}" y2="{H - PAD + 4}" class="axis"/>'
                f'<text x="{a:.1f}" y="{H - PAD + 14}" text-anchor="middle" class="tick">{v:.{dx}f}</text>')
    ys, dy = _nice(y0, y1, whole=whole_y)
    for v in ys:
        _, b = px(x0, v)
        out += (f'<line x1="{PAD - 4}" y1="{b:.1f}" x2="{PAD}" y2="{b:.1f}" class="axis"/>'
                f'<text x="{PAD - 6}" y="{b + 3:.1f}" text-anchor="end" class="tick">{v:.{dy}f}</text>')
    return out


def _ylabel(text: str) -> str:
    return f'<text x="10" y="{H / 2}" class="l" transform="rotate(-90 10 {H / 2})" text-anchor="middle">{escape(text)}</text>' if text else ""


def _frame(title: str, xlabel: str, body: str, kind: str) -> str:
    return (f'<svg class="chart {kind}" role="img" aria-label="{escape(title)}" viewBox="0 0 {W} {H}" width="{W}" height="{H}">'
            f'<title>{escape(title)}</title>'
            f'<text x="{W / 2}" y="14" text-anchor="middle" class="t">{escape(title)}</text>'
            f'<line x1="{PAD}" y1="{H - PAD}" x2="{W - 8}" y2="{H - PAD}" class="axis"/>'
            f'<line x1="{PAD}" y1="22" x2="{PAD}" y2="{H - PAD}" class="axis"/>'
            f'<text x="{W / 2}" y="{H - 4}" text-anchor="middle" class="l">{escape(xlabel)}</text>{body}</svg>')


def histogram(values, title: str, xlabel: str, bins: int = 20) -> str:
    values = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=np.float64)
    if len(values) == 0:
        return _frame(title + " (no data)", xlabel, "", "histogram")
    lo, hi = float(values.min()), float(values.max())
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    counts, edges = np.histogram(values, bins=bins, range=(lo, hi))
    peak = max(int(counts.max()), 1)
    step = _step(0, peak, whole=True)
    top = float(np.ceil(peak / step) * step)  # the axis ends on a tick, so the tallest bar is read off one
    bw = (W - PAD - 8) / bins
    bars = "".join(
        f'<rect class="bar" x="{PAD + i * bw:.1f}" y="{H - PAD - c / top * (H - PAD - 24):.1f}" width="{bw - 1:.1f}" '
        f'height="{c / top * (H - PAD - 24):.1f}"><title>{edges[i]:.2f}..{edges[i + 1]:.2f}: {c}</title></rect>'
        for i, c in enumerate(counts))
    def px(x, y):
        return PAD + (x - lo) / (hi - lo) * (W - PAD - 8), H - PAD - y / top * (H - PAD - 24)

    ticks = _axes(lo, hi, 0, top, px, whole_y=True) + _ylabel("episodes")
    return _frame(title, xlabel, bars + ticks, "histogram")


MAX_LINE_POINTS = 400  # a series drawn with more is thinned to this many (a thesis-preset loss curve has ~20k steps)
MAX_DOTS = 50  # points are marked with dots only up to this many


def _drawable(xs, ys) -> tuple[list[float], list[float], bool]:
    """The finite points of a series (a diverged loss is inf or NaN), thinned to MAX_LINE_POINTS
    evenly spaced ones with the last kept: the page that polls a running job's curve every second
    stays a few KB. -> (xs, ys, whether any point was not finite)."""
    pts = [(float(x), float(y)) for x, y in zip(xs, ys) if math.isfinite(x) and math.isfinite(y)]
    dropped = len(pts) < min(len(xs), len(ys))
    if len(pts) > MAX_LINE_POINTS:
        keep = np.unique(np.linspace(0, len(pts) - 1, MAX_LINE_POINTS).round().astype(int))
        pts = [pts[i] for i in keep]
    return [p[0] for p in pts], [p[1] for p in pts], dropped


def lines(series: list[tuple[list[float], list[float], str]], title: str, xlabel: str,
          marks: list[tuple[float, float]] | None = None, ylabel: str = "") -> str:
    """Line chart of ``(xs, ys, label)`` series; ``marks`` are points drawn as diamonds (e.g. scheduled runs).
    Points that are not finite are left out (the title says so), and a long series is thinned (``_drawable``)."""
    drawn = [_drawable(sx, sy) for sx, sy, _ in series]
    series = [(sx, sy, label) for (sx, sy, _), (_, _, label) in zip(drawn, series)]
    if any(dropped for *_, dropped in drawn):
        title += " (values that are not finite left out)"
    xs = [x for s in series for x in s[0]] + [m[0] for m in marks or []]
    ys = [y for s in series for y in s[1]] + [m[1] for m in marks or []]
    if not xs:
        return _frame(title + " (no data)", xlabel, "", "lines")
    x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
    if x1 <= x0:  # one point: a unit range from it (around it, x would go below its origin: "-0.5 minutes")
        x1 = x0 + 1
    if y1 <= y0:
        y0, y1 = y0 - 0.5, y1 + 0.5

    def px(x, y):
        return PAD + (x - x0) / (x1 - x0) * (W - PAD - 12), H - PAD - (y - y0) / (y1 - y0) * (H - PAD - 28)

    body = ""
    for i, (sx, sy, label) in enumerate(series):
        pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in (px(x, y) for x, y in zip(sx, sy)))
        body += f'<polyline class="line s{i % 6}" points="{pts}"><title>{escape(label)}</title></polyline>'
        if len(sx) <= MAX_DOTS:
            body += "".join(f'<circle class="dot s{i % 6}" cx="{a:.1f}" cy="{b:.1f}" r="2.5"/>' for a, b in (px(x, y) for x, y in zip(sx, sy)))
    for x, y in marks or []:
        a, b = px(x, y)
        body += f'<path class="mark" d="M{a:.1f},{b - 5:.1f} l5,5 l-5,5 l-5,-5 z"><title>scheduled</title></path>'
    body += _axes(x0, x1, y0, y1, px) + _ylabel(ylabel)
    return _frame(title, xlabel, body, "lines")

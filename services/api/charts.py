"""Small server-side charts as inline SVG for the dashboard: a histogram and a line chart.

The page needs no charting library and no build step: a chart is a few dozen SVG elements
rendered with the HTML fragment that shows it.
"""

from __future__ import annotations

from html import escape

import numpy as np

W, H, PAD = 420, 180, 32


def _frame(title: str, xlabel: str, body: str, kind: str) -> str:
    return (f'<svg class="chart {kind}" role="img" aria-label="{escape(title)}" viewBox="0 0 {W} {H}" width="{W}" height="{H}">'
            f'<title>{escape(title)}</title>'
            f'<text x="{W / 2}" y="14" text-anchor="middle" class="t">{escape(title)}</text>'
            f'<line x1="{PAD}" y1="{H - PAD}" x2="{W - 8}" y2="{H - PAD}" class="axis"/>'
            f'<line x1="{PAD}" y1="22" x2="{PAD}" y2="{H - PAD}" class="axis"/>'
            f'<text x="{W / 2}" y="{H - 6}" text-anchor="middle" class="l">{escape(xlabel)}</text>{body}</svg>')


def histogram(values, title: str, xlabel: str, bins: int = 20) -> str:
    values = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=np.float64)
    if len(values) == 0:
        return _frame(title + " (no data)", xlabel, "", "histogram")
    lo, hi = float(values.min()), float(values.max())
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    counts, edges = np.histogram(values, bins=bins, range=(lo, hi))
    top = max(int(counts.max()), 1)
    bw = (W - PAD - 8) / bins
    bars = "".join(
        f'<rect class="bar" x="{PAD + i * bw:.1f}" y="{H - PAD - c / top * (H - PAD - 24):.1f}" width="{bw - 1:.1f}" '
        f'height="{c / top * (H - PAD - 24):.1f}"><title>{edges[i]:.2f}..{edges[i + 1]:.2f}: {c}</title></rect>'
        for i, c in enumerate(counts))
    ticks = (f'<text x="{PAD}" y="{H - PAD + 12}" class="l">{lo:.1f}</text>'
             f'<text x="{W - 8}" y="{H - PAD + 12}" text-anchor="end" class="l">{hi:.1f}</text>'
             f'<text x="{PAD - 4}" y="26" text-anchor="end" class="l">{top}</text>')
    return _frame(title, xlabel, bars + ticks, "histogram")


def lines(series: list[tuple[list[float], list[float], str]], title: str, xlabel: str,
          marks: list[tuple[float, float]] | None = None) -> str:
    """Line chart of ``(xs, ys, label)`` series; ``marks`` are points drawn as diamonds (e.g. scheduled runs)."""
    xs = [x for s in series for x in s[0]] + [m[0] for m in marks or []]
    ys = [y for s in series for y in s[1]] + [m[1] for m in marks or []]
    if not xs:
        return _frame(title + " (no data)", xlabel, "", "lines")
    x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
    x1, y1 = (x1 if x1 > x0 else x0 + 1), (y1 if y1 > y0 else y0 + 1)

    def px(x, y):
        return PAD + (x - x0) / (x1 - x0) * (W - PAD - 12), H - PAD - (y - y0) / (y1 - y0) * (H - PAD - 28)

    body = ""
    for i, (sx, sy, label) in enumerate(series):
        pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in (px(x, y) for x, y in zip(sx, sy)))
        body += f'<polyline class="line s{i % 6}" points="{pts}"><title>{escape(label)}</title></polyline>'
        body += "".join(f'<circle class="dot s{i % 6}" cx="{a:.1f}" cy="{b:.1f}" r="2.5"/>' for a, b in (px(x, y) for x, y in zip(sx, sy)))
    for x, y in marks or []:
        a, b = px(x, y)
        body += f'<path class="mark" d="M{a:.1f},{b - 5:.1f} l5,5 l-5,5 l-5,-5 z"><title>scheduled</title></path>'
    body += (f'<text x="{PAD - 4}" y="30" text-anchor="end" class="l">{y1:.1f}</text>'
             f'<text x="{PAD - 4}" y="{H - PAD}" text-anchor="end" class="l">{y0:.1f}</text>')
    return _frame(title, xlabel, body, "lines")

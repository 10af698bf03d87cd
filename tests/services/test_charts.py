"""The dashboard's SVG charts (services.api.charts): what their axes say."""

from __future__ import annotations

import re

from services.api import charts


def _ticks(svg: str, anchor: str) -> list[float]:
    """Tick values of one axis: x ticks are centred under their marks, y ticks end at theirs."""
    return [float(v) for v in re.findall(rf'text-anchor="{anchor}" class="tick">([^<]+)<', svg)]


def test_a_histogram_counts_whole_episodes_and_its_axis_reaches_the_tallest_bar():
    for values, tallest in (([1.0, 1.0, 3.0], 2), ([0.0] * 5 + [1.0, 2.0, 2.0], 5), ([float(v % 7) for v in range(200)], 29)):
        ys = _ticks(charts.histogram(values, "returns", "return"), "end")
        assert ys and all(v == int(v) for v in ys), ys  # no "0.5 episodes"
        assert max(ys) >= tallest, (ys, tallest)  # the tallest bar is read off a tick


def test_a_one_point_line_chart_starts_at_its_point():
    svg = charts.lines([([0.0], [-0.47], "return")], "evaluations", "minutes since then", ylabel="mean return")
    xs = _ticks(svg, "middle")
    assert xs and min(xs) >= 0, xs  # no "-0.5 minutes since" the first evaluation
    assert "mean return" in svg


def test_a_time_axis_reads_in_minutes_hours_or_days_by_its_span():
    from services.api.routes.ui import _time_unit

    assert [_time_unit(s)[0] for s in (0, 3600, 7200, 7201, 86400, 172801, 30 * 86400)] == [
        "minutes", "minutes", "minutes", "hours", "hours", "days", "days"]


def test_a_diverged_or_long_loss_curve_draws_its_finite_points_thinned():
    """A loss that went to inf or NaN (a learning rate too high) had made the polled jobs page a 500, or
    a polyline with "nan" in it; a thesis-preset curve (~20k steps) drew 20k dots into a page fetched
    every second. Now: the finite points, at most MAX_LINE_POINTS of them, the last one kept."""
    for losses in ([2.1, 1.9, float("inf"), float("nan")], [float("nan"), 2.0, 1.5], [float("-inf"), 1.0]):
        svg = charts.lines([(list(range(len(losses))), losses, "loss")], "loss", "step")
        assert "nan" not in svg and "inf" not in svg.replace("finite", "") and "(values that are not finite left out)" in svg, svg
    n = 19_531
    svg = charts.lines([(list(range(1, n + 1)), [1.0 / k for k in range(1, n + 1)], "loss")], "loss", "step")
    points = re.search(r'<polyline class="line s0" points="([^"]+)"', svg).group(1).split()
    assert len(points) == charts.MAX_LINE_POINTS and "<circle" not in svg and len(svg) < 20_000, (len(points), len(svg))
    assert max(_ticks(svg, "middle")) >= 15_000  # the x axis still spans the whole run
    assert "(no data)" in charts.lines([([0, 1], [float("nan")] * 2, "loss")], "loss", "step")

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

"""Hand-written inline SVG charts for the HTML leaderboard.

Small pure functions that return SVG strings. Coordinates are printed with a fixed number of
decimals, so the same data always gives the same bytes, and every label is escaped here,
where it is embedded, because suite and agent names are user input.
"""

from __future__ import annotations

import html
import math
from collections.abc import Callable, Sequence

from harness.leaderboard.tables import CurveBand
from harness.stats import Summary

# Tableau 10: distinguishable, colour-blind aware.
PALETTE = ("#4e79a7", "#f28e2b", "#e15759", "#76b7b2", "#59a14f",
           "#edc948", "#b07aa1", "#ff9da7", "#9c755f", "#bab0ac")
DASHES = ("", "7 3", "2 2", "9 3 2 3", "4 4")
"""Stroke dash patterns: series ``i`` gets colour ``i % 10`` and dash ``i // 10``, so up to
``len(PALETTE) * len(DASHES)`` series look different."""
PANEL_SERIES = len(PALETTE)
"""Series per panel of a small-multiples chart: every series of a panel has its own colour."""
FONT = 'font-family="sans-serif" font-size="11"'
WIDTH = 640
TITLE_X = 8
"""Left edge of the visible title (px); lines keep the same margin on the right."""
TITLE_CHAR_PX = 7.5
"""About the width of one character of the 13 px bold title."""
TITLE_LINE_PX = 16
"""Height of one line of the title."""


def colour(index: int) -> str:
    """The palette colour of the ``index``-th series."""
    return PALETTE[index % len(PALETTE)]


def dash(index: int) -> str:
    """The dash pattern of the ``index``-th series (empty: solid); with :func:`colour` the
    first ``len(PALETTE) * len(DASHES)`` series all differ."""
    return DASHES[(index // len(PALETTE)) % len(DASHES)]


def stroke(index: int, width: float = 1.8) -> str:
    """The ``stroke`` attributes of the ``index``-th series' line."""
    pattern = dash(index)
    return (f'stroke="{colour(index)}" stroke-width="{width:g}"'
            + (f' stroke-dasharray="{pattern}"' if pattern else ""))


def legend_entry(x: float, y: float, index: int, label: str) -> list[str]:
    """A legend line sample in the series' colour and dash, with its ``label`` (class
    ``legend-label``, so a browser test can read every legend's entries)."""
    return [f'<line x1="{num(x)}" y1="{num(y - 4)}" x2="{num(x + 22)}" y2="{num(y - 4)}" '
            f'{stroke(index, 2.5)}/>',
            text(x + 28, y, label, extra=' class="legend-label"')]


def num(value: float) -> str:
    """A pixel coordinate with one decimal; ``-0.0`` prints as ``0.0``."""
    return f"{round(value, 1) + 0.0:.1f}"


def tick_label(value: float) -> str:
    """A short axis label: ``2500``, ``50k``, ``1.5M``, ``0.25``."""
    value = round(value, 10) + 0.0
    if abs(value) >= 1e6:
        return f"{value / 1e6:g}M"
    if abs(value) >= 1e4:
        return f"{value / 1e3:g}k"
    return f"{value:g}"


def nice_ticks(low: float, high: float, count: int = 5) -> tuple[float, float, tuple[float, ...]]:
    """An axis range covering [low, high] with round tick values (steps of 1, 2 or 5 × 10^k).

    Returns:
        ``(axis_low, axis_high, ticks)`` with the axis ends on ticks.
    """
    if high <= low:
        pad = abs(low) * 0.1 or 1.0
        low, high = low - pad, high + pad
    raw = (high - low) / count
    magnitude = 10.0 ** math.floor(math.log10(raw))
    step = next(m * magnitude for m in (1, 2, 5, 10) if m * magnitude >= raw)
    first, last = math.floor(low / step), math.ceil(high / step)
    ticks = tuple(k * step for k in range(first, last + 1))
    return ticks[0], ticks[-1], ticks


def scale(value: float, low: float, high: float, start: float, end: float) -> float:
    """Map ``value`` from [low, high] to pixels [start, end] (``end < start`` flips the axis)."""
    return start + (value - low) / (high - low) * (end - start)


def text(x: float, y: float, content: str, anchor: str = "start", extra: str = "") -> str:
    """An escaped ``<text>`` element."""
    return (f'<text x="{num(x)}" y="{num(y)}" text-anchor="{anchor}"{extra}>'
            f"{html.escape(content)}</text>")


def title_lines(title: str, width: float) -> list[str]:
    """``title`` broken at spaces into lines that fit a chart ``width`` px wide (about
    :data:`TITLE_CHAR_PX` per character); a word longer than a line gets a line of its own."""
    room = max(1, int((width - 2 * TITLE_X) // TITLE_CHAR_PX))
    lines = [""]
    for word in title.split(" "):
        if lines[-1] and len(lines[-1]) + 1 + len(word) > room:
            lines.append(word)
        else:
            lines[-1] = f"{lines[-1]} {word}" if lines[-1] else word
    return lines


def frame(width: float, height: float, title: str, body: Sequence[str]) -> str:
    """The ``<svg>`` root with an accessible title, the visible title and ``body``.

    A title too long for ``width`` is wrapped (:func:`title_lines`); each extra line moves
    ``body`` down by :data:`TITLE_LINE_PX` and makes the chart that much taller.
    """
    label = html.escape(title)
    lines = title_lines(title, width)
    shift = TITLE_LINE_PX * (len(lines) - 1)
    height += shift
    heading = [text(TITLE_X, 18 + TITLE_LINE_PX * i, line,
                    extra=' font-weight="bold" font-size="13"') for i, line in enumerate(lines)]
    content = [f'<g transform="translate(0 {num(shift)})">', *body, "</g>"] if shift else body
    return "\n".join([
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{num(width)}" height="{num(height)}" '
        f'viewBox="0 0 {num(width)} {num(height)}" role="img" aria-label="{label}" {FONT}>',
        f"<title>{label}</title>",
        *heading,
        *content,
        "</svg>"])


def plot_area(left: float, top: float, right: float, bottom: float,
              y_ticks: Sequence[float], py: Callable[[float], float]) -> list[str]:
    """The plot rectangle with a light horizontal grid line and a label per y tick."""
    body = [f'<rect x="{num(left)}" y="{num(top)}" width="{num(right - left)}" '
            f'height="{num(bottom - top)}" fill="none" stroke="#999"/>']
    for tick in y_ticks:
        body.append(f'<line x1="{num(left)}" y1="{num(py(tick))}" x2="{num(right)}" '
                    f'y2="{num(py(tick))}" stroke="#e5e5e5"/>')
        body.append(text(left - 6, py(tick) + 4, tick_label(tick), anchor="end"))
    return body


def axis_labels(left: float, top: float, right: float, bottom: float, x_label: str,
                y_label: str) -> list[str]:
    """The x label under the plot area and the y label rotated along its left side."""
    middle = (top + bottom) / 2
    return [text((left + right) / 2, bottom + 34, x_label, anchor="middle"),
            text(14, middle, y_label, anchor="middle",
                 extra=f' transform="rotate(-90 14 {num(middle)})"')]


def no_data_chart(title: str) -> str:
    """A small chart that says "no data", for sections without the plotted values."""
    return frame(WIDTH, 70, title, [text(WIDTH / 2, 48, "no data", anchor="middle",
                                         extra=' fill="#777"')])


def _points(xs: Sequence[float], ys: Sequence[float]) -> str:
    return " ".join(f"{num(x)},{num(y)}" for x, y in zip(xs, ys))


def _extent(series: Sequence[tuple[str, CurveBand]]) -> tuple[tuple[float, float],
                                                              tuple[float, float]]:
    """((min step, max step), (min value, max value)) over every band of ``series``."""
    steps = [s for _, band in series for s in band.steps]
    values = [v for _, band in series for v in (*band.low, *band.high)]
    return (min(steps), max(steps)), (min(values), max(values))


def learning_curve_chart(
    series: Sequence[tuple[str, CurveBand]], title: str,
    x_label: str = "environment frames", y_label: str = "episode return",
    width: float = WIDTH, first_index: int = 0,
    extent: tuple[tuple[float, float], tuple[float, float]] | None = None,
    diagonal: bool = False,
) -> str:
    """Mean curves with min-max bands across seeds, each series in its own colour and dash
    (:func:`stroke`), legend below.

    Args:
        series: ``(label, band)`` per cell, drawn in this order.
        title: the chart title.
        x_label: x-axis caption.
        y_label: y-axis caption.
        width: the chart width in px.
        first_index: the style index of the first series (a panel of small multiples
            continues its neighbours' styles).
        extent: ``((x min, x max), (y min, y max))`` to share axes across panels; the data's
            own extent when None.
        diagonal: draw the line y = x (the chance line of a ROC curve).

    Returns:
        An SVG string; the "no data" chart when ``series`` is empty.
    """
    if not series:
        return no_data_chart(title)
    left, right, top, bottom = 64.0, width - 16.0, 36.0, 276.0
    (x_min, x_max), (y_min, y_max) = extent or _extent(series)
    x_low, x_high, x_ticks = nice_ticks(x_min, x_max)
    y_low, y_high, y_ticks = nice_ticks(y_min, y_max)

    def px(step: float) -> float:
        return scale(step, x_low, x_high, left, right)

    def py(value: float) -> float:
        return scale(value, y_low, y_high, bottom, top)

    body = plot_area(left, top, right, bottom, y_ticks, py)
    for tick in x_ticks:
        body.append(text(px(tick), bottom + 16, tick_label(tick), anchor="middle"))
    body += axis_labels(left, top, right, bottom, x_label, y_label)
    if diagonal:
        low, high = max(x_low, y_low), min(x_high, y_high)
        body.append(f'<line x1="{num(px(low))}" y1="{num(py(low))}" x2="{num(px(high))}" '
                    f'y2="{num(py(high))}" stroke="#aaa" stroke-dasharray="3 3"/>')
    for row, (label, band) in enumerate(series):
        index = first_index + row
        hue = colour(index)
        xs = [px(s) for s in band.steps]
        if len(xs) == 1:
            body.append(f'<circle cx="{num(xs[0])}" cy="{num(py(band.mean[0]))}" r="3" '
                        f'fill="{hue}"/>')
        else:
            if band.low != band.high:
                outline = _points(xs + xs[::-1],
                                  [py(v) for v in (*band.high, *band.low[::-1])])
                body.append(f'<polygon points="{outline}" fill="{hue}" fill-opacity="0.18" '
                            f'stroke="none"/>')
            body.append(f'<polyline points="{_points(xs, [py(v) for v in band.mean])}" '
                        f'fill="none" {stroke(index)}/>')
        body += legend_entry(left, bottom + 52 + 18 * row, index, label)
    return frame(width, bottom + 52 + 18 * len(series), title, body)


def small_multiples(
    series: Sequence[tuple[str, CurveBand]], title: str, x_label: str = "environment frames",
    y_label: str = "episode return", per_panel: int = PANEL_SERIES,
) -> list[str]:
    """:func:`learning_curve_chart` panels of at most ``per_panel`` series each, on shared
    axes, the styles continuing from panel to panel (so no two series of the figure share a
    colour and dash up to ``len(PALETTE) * len(DASHES)`` series).

    Returns:
        One SVG string per panel, titled ``title`` (plus ``(panel k of n)`` when split); the
        "no data" chart when ``series`` is empty.
    """
    if not series:
        return [no_data_chart(title)]
    extent = _extent(series)
    chunks = [series[i:i + per_panel] for i in range(0, len(series), per_panel)]
    return [learning_curve_chart(
        chunk, title if len(chunks) == 1 else f"{title} (panel {k + 1} of {len(chunks)})",
        x_label=x_label, y_label=y_label, first_index=k * per_panel, extent=extent)
        for k, chunk in enumerate(chunks)]


def _whisker(summary: Summary, y: float, px: Callable[[float], float], hue: str) -> list[str]:
    if not (math.isfinite(summary.ci_low) and math.isfinite(summary.ci_high)):
        return []
    x0, x1 = px(summary.ci_low), px(summary.ci_high)
    return [f'<line x1="{num(x0)}" y1="{num(y)}" x2="{num(x1)}" y2="{num(y)}" stroke="{hue}" '
            f'stroke-width="1.5"/>',
            *(f'<line x1="{num(x)}" y1="{num(y - 3)}" x2="{num(x)}" y2="{num(y + 3)}" '
              f'stroke="{hue}" stroke-width="1.5"/>' for x in (x0, x1))]


def dumbbell_chart(
    rows: Sequence[tuple[str, Summary | None, Summary | None]], title: str,
    names: tuple[str, str] = ("return/train", "return/test"),
) -> str:
    """Two estimates per row (circle and square) with CI whiskers, joined by a line.

    Args:
        rows: ``(label, first, second)`` per cell; a missing or non-finite estimate is skipped.
        title: the chart title.
        names: legend names of the first and second estimate.

    Returns:
        An SVG string; the "no data" chart when no row has a finite estimate.
    """
    def finite(summary: Summary | None) -> Summary | None:
        return summary if summary is not None and math.isfinite(summary.value) else None

    drawn = [(label, finite(first), finite(second)) for label, first, second in rows]
    drawn = [row for row in drawn if row[1] is not None or row[2] is not None]
    if not drawn:
        return no_data_chart(title)
    left = min(max(12.0 + 6.5 * max(len(label) for label, _, _ in drawn), 90.0), 320.0)
    right, top, row_h = left + 420.0, 48.0, 26.0
    bottom = top + row_h * len(drawn)
    extent = [v for _, *pair in drawn for s in pair if s is not None
              for v in (s.value, s.ci_low, s.ci_high) if math.isfinite(v)]
    x_low, x_high, x_ticks = nice_ticks(min(extent), max(extent))

    def px(value: float) -> float:
        return scale(value, x_low, x_high, left, right)

    hues = (PALETTE[0], PALETTE[2])
    body = [f'<circle cx="{num(left + 5)}" cy="32" r="4.5" fill="{hues[0]}"/>',
            text(left + 14, 36, names[0], extra=' class="legend-label"'),
            f'<rect x="{num(left + 130)}" y="28" width="8" height="8" fill="{hues[1]}"/>',
            text(left + 144, 36, names[1], extra=' class="legend-label"')]
    for tick in x_ticks:
        body.append(f'<line x1="{num(px(tick))}" y1="{num(top)}" x2="{num(px(tick))}" '
                    f'y2="{num(bottom)}" stroke="#e5e5e5"/>')
        body.append(text(px(tick), bottom + 16, tick_label(tick), anchor="middle"))
    for index, (label, first, second) in enumerate(drawn):
        y = top + row_h * index + row_h / 2
        body.append(text(left - 8, y + 4, label, anchor="end"))
        if first is not None and second is not None:
            body.append(f'<line x1="{num(px(first.value))}" y1="{num(y)}" '
                        f'x2="{num(px(second.value))}" y2="{num(y)}" stroke="#bbb" '
                        f'stroke-width="3"/>')
        if first is not None:
            body.extend(_whisker(first, y - 4, px, hues[0]))
            body.append(f'<circle cx="{num(px(first.value))}" cy="{num(y)}" r="4.5" '
                        f'fill="{hues[0]}"/>')
        if second is not None:
            body.extend(_whisker(second, y + 4, px, hues[1]))
            body.append(f'<rect x="{num(px(second.value) - 4)}" y="{num(y - 4)}" width="8" '
                        f'height="8" fill="{hues[1]}"/>')
    return frame(right + 20, bottom + 28, title, body)


# Sequential blues (ColorBrewer "Blues" ends) for heatmaps: light = low, dark = high.
HEAT_LOW = (247, 251, 255)
HEAT_HIGH = (8, 48, 107)
HEAT_LEGEND_STEPS = 10


def heat_colour(value: float, low: float = 0.0, high: float = 1.0) -> str:
    """The heatmap colour of ``value`` on [low, high] (clipped), as ``#rrggbb``."""
    t = min(max((value - low) / (high - low), 0.0), 1.0) if math.isfinite(value) else 0.0
    r, g, b = (round(a + t * (z - a)) for a, z in zip(HEAT_LOW, HEAT_HIGH))
    return f"#{r:02x}{g:02x}{b:02x}"


def heatmap_chart(
    values: Sequence[Sequence[float]], row_labels: Sequence[str], title: str,
    column_prefix: str = "head", caption: str = "mean attention weight",
) -> str:
    """A [columns × rows] matrix drawn with rows down and columns across, on a fixed [0, 1]
    colour scale (so charts compare), each square printed with its value, legend below.

    Args:
        values: ``[columns][rows]``, e.g. ``[heads][rows]`` attention weights.
        row_labels: one label per row, drawn left of it.
        title: the chart title.
        column_prefix: columns are labelled ``<prefix> 0``, ``<prefix> 1``, …
        caption: what the colour scale measures.

    Returns:
        An SVG string; the "no data" chart when ``values`` is empty.
    """
    if not values or not values[0]:
        return no_data_chart(title)
    cell_w, cell_h = 64.0, 22.0
    left = min(max(16.0 + 6.5 * max(len(label) for label in row_labels), 60.0), 320.0)
    top = 50.0
    bottom = top + cell_h * len(row_labels)
    body = [text(left + cell_w * (c + 0.5), top - 8, f"{column_prefix} {c}", anchor="middle")
            for c in range(len(values))]
    for r, label in enumerate(row_labels):
        y = top + cell_h * r
        body.append(text(left - 8, y + cell_h / 2 + 4, label, anchor="end"))
        for c, column in enumerate(values):
            value = column[r]
            x = left + cell_w * c
            body.append(f'<rect x="{num(x)}" y="{num(y)}" width="{num(cell_w)}" '
                        f'height="{num(cell_h)}" fill="{heat_colour(value)}" stroke="#fff"/>')
            ink = "#fff" if math.isfinite(value) and value > 0.5 else "#222"
            body.append(text(x + cell_w / 2, y + cell_h / 2 + 4,
                             f"{value:.3f}" if math.isfinite(value) else "—", anchor="middle",
                             extra=f' fill="{ink}"'))
    step_w, legend_y = 16.0, bottom + 18
    for k in range(HEAT_LEGEND_STEPS):
        body.append(f'<rect x="{num(left + step_w * k)}" y="{num(legend_y)}" '
                    f'width="{num(step_w)}" height="10" '
                    f'fill="{heat_colour((k + 0.5) / HEAT_LEGEND_STEPS)}"/>')
    legend_w = step_w * HEAT_LEGEND_STEPS
    body += [text(left + legend_w * t, legend_y + 24, tick_label(t), anchor="middle")
             for t in (0.0, 0.5, 1.0)]
    body.append(text(left + legend_w + 10, legend_y + 9, caption))
    # wide enough for the bold title on one line too, up to WIDTH (then frame wraps it)
    width = max(left + cell_w * len(values) + 16, left + legend_w + 26 + 6.5 * len(caption),
                min(2 * TITLE_X + TITLE_CHAR_PX * len(title), WIDTH))
    return frame(width, legend_y + 34, title, body)


def level_sweep_chart(
    series: Sequence[tuple[str, Sequence[tuple[int, Summary]]]], levels: Sequence[int],
    title: str, y_label: str, x_label: str = "train_levels (log scale)",
) -> str:
    """IQM with CI whiskers versus number of training levels on a log x axis, one line per
    series, a tick at every swept value, legend below.

    Args:
        series: ``(label, [(train_levels, summary), ...])`` per line, points sorted by
            ``train_levels``; a point with a non-finite CI is drawn without whiskers.
        levels: the swept ``train_levels`` (positive), one x tick each.
        title: the chart title.
        y_label: y-axis caption (the metric).
        x_label: x-axis caption.

    Returns:
        An SVG string; the "no data" chart when no series has a point.
    """
    drawn = [(label, points) for label, points in series if points]
    if not drawn or not levels:
        return no_data_chart(title)
    left, right, top, bottom = 64.0, WIDTH - 16.0, 36.0, 276.0
    log_low, log_high = math.log10(min(levels)), math.log10(max(levels))
    pad = (log_high - log_low) * 0.05 or 0.5
    log_low, log_high = log_low - pad, log_high + pad
    extent = [v for _, points in drawn for _, s in points
              for v in (s.value, s.ci_low, s.ci_high) if math.isfinite(v)]
    y_low, y_high, y_ticks = nice_ticks(min(extent), max(extent))

    def px(k: float) -> float:
        return scale(math.log10(k), log_low, log_high, left, right)

    def py(value: float) -> float:
        return scale(value, y_low, y_high, bottom, top)

    body = plot_area(left, top, right, bottom, y_ticks, py)
    for k in sorted(set(levels)):
        body.append(f'<line x1="{num(px(k))}" y1="{num(top)}" x2="{num(px(k))}" '
                    f'y2="{num(bottom)}" stroke="#e5e5e5"/>')
        body.append(text(px(k), bottom + 16, tick_label(k), anchor="middle"))
    body += axis_labels(left, top, right, bottom, x_label, y_label)
    for index, (label, points) in enumerate(drawn):
        hue = colour(index)
        if len(points) > 1:
            xy = _points([px(k) for k, _ in points], [py(s.value) for _, s in points])
            body.append(f'<polyline points="{xy}" fill="none" {stroke(index)}/>')
        for k, s in points:
            x = px(k)
            if math.isfinite(s.ci_low) and math.isfinite(s.ci_high):
                y0, y1 = py(s.ci_low), py(s.ci_high)
                body.append(f'<line x1="{num(x)}" y1="{num(y0)}" x2="{num(x)}" y2="{num(y1)}" '
                            f'stroke="{hue}" stroke-width="1.5"/>')
                body.extend(f'<line x1="{num(x - 3)}" y1="{num(y)}" x2="{num(x + 3)}" '
                            f'y2="{num(y)}" stroke="{hue}" stroke-width="1.5"/>' for y in (y0, y1))
            body.append(f'<circle cx="{num(x)}" cy="{num(py(s.value))}" r="3.5" fill="{hue}"/>')
        body += legend_entry(left, bottom + 52 + 18 * index, index, label)
    return frame(WIDTH, bottom + 52 + 18 * len(drawn), title, body)

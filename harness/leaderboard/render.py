"""Leaderboard -> Markdown, CSV and self-contained HTML text.

Renderers are pure: the same :class:`Leaderboard` gives the same bytes (fixed float formats,
no clock, sorted rows). Every string that comes from the store is user input and is escaped
for the format it lands in.
"""

from __future__ import annotations

import csv
import html
import io
import math
import re
from collections.abc import Mapping, Sequence

from harness.leaderboard import svg
from harness.leaderboard.detection import DETECTION_COLUMNS, DetectionRow, Floor, RocCurve
from harness.leaderboard.generalization import AttentionMap, LevelSweep, SweepLine
from harness.leaderboard.ranking import (
    AT_CHANCE, auroc_at_chance, return_at_chance, with_arrow,
)
from harness.leaderboard.tables import (
    BOOTSTRAP_REPS, BOOTSTRAP_SEED, CI_LEVEL, EVAL_RETURN_CURVES, LEARNING_CURVE, Cell,
    CurveBand, Leaderboard, Section, rate_bands,
)
from harness.stats import Summary

TITLE = "Bellwether leaderboard"
SUITES_DIR = "suites"
"""The leaderboard subfolder of the suite pages."""
CSV_COLUMNS = ("suite", "env", "agent", "attack", "defense", "metric", "n", "iqm", "ci_low",
               "ci_high", "mean", "median", "runs_ok", "runs_total", "status")
"""``status`` is the cell's: ``ok`` (every run ok), ``partial`` (some runs not ok) or ``failed``
(no run ok: its rows keep ``n`` 0 and ``nan`` estimates)."""
NO_RUNS = "No runs in the store yet; run a suite first (`bellwether run <suite.toml>`)."
MISSING = "—"
ESTIMATE_HEADER = f"IQM [{CI_LEVEL:.0%} CI]"
LEVELS_TITLE = "Generalization vs number of training levels"
LEVELS_ID = "train-levels"
DETECTION_TITLE = "Detectors"
DETECTION_ID = "detectors"
DETECTION_KEY_HEADER = ("suite", "env", "agent", "defense", "detector", "attack", "rate",
                        "attack label", "runs")
FLOOR_HEADER = ("suite", "env", "agent", "detector or defense", "metric", "floor (IQM)",
                "worst attack", "families")
DETECTION_NOTE = ("Per detector and attack: IQM [95% CI] over seeds. Thresholds of tpr@*, pcr "
                  "and delay_frames come from the matched clean run of each seed. The floor is "
                  "the worst attack (family and rate) of each detector's AUROC, and of each "
                  "defense's defense/recovery.")


def format_number(value: float) -> str:
    """Four significant digits, no exponent below 10^4 in magnitude; NaN prints as ``—``."""
    if math.isnan(value):
        return MISSING
    value += 0.0  # -0.0 -> 0.0
    if math.isinf(value) or abs(value) >= 1e4:
        return f"{value:.0f}"
    return f"{value:.4g}"


def format_estimate(summary: Summary | None) -> str:
    """``IQM [low, high]``; ``—`` without finite values; empty when the metric is absent."""
    if summary is None:
        return ""
    if summary.n == 0:
        return MISSING
    return (f"{format_number(summary.value)} "
            f"[{format_number(summary.ci_low)}, {format_number(summary.ci_high)}]")


def format_csv_number(value: float) -> str:
    """Six significant digits, ``nan`` for a missing value (both parse with ``float``)."""
    return "nan" if math.isnan(value) else f"{value + 0.0:.6g}"


def describe_statistics() -> str:
    """The sentence that says how every estimate was computed."""
    return (f"Each value is the IQM over seeds of the ok runs, with a stratified-bootstrap "
            f"{CI_LEVEL:.0%} CI ({BOOTSTRAP_REPS} resamples, seed {BOOTSTRAP_SEED}): "
            f"IQM [low, high].")


def describe_counts(board: Leaderboard) -> str:
    """``N of M runs ok in K cells``."""
    return f"{board.runs_ok} of {board.runs_total} runs ok in {len(board.cells)} cells."


def _section_title(section: Section) -> str:
    return f"{section.suite} / {section.env}"


def _error_text(error: str) -> str:
    return error or "(no error text)"


# -- Markdown -------------------------------------------------------------------------------

def md_text(value: str) -> str:
    """Text safe inside a Markdown table cell: HTML entities for ``<>&``, escaped pipes."""
    return html.escape(" ".join(value.split()), quote=False).replace("|", "\\|")


def md_link(target: str) -> str:
    """A Markdown link to ``target`` (a path relative to the leaderboard folder, so it works
    wherever the folder is opened), the target as its text."""
    text = md_text(target).replace("[", "\\[").replace("]", "\\]")
    href = "".join(c if c.isalnum() or c in "/._-#" else f"%{ord(c):02X}" for c in target)
    return f"[{text}]({href})"


def _md_row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return [_md_row([md_text(h) for h in header]), _md_row(["---"] * len(header)),
            *(_md_row(row) for row in rows)]


def _md_key(cell: Cell) -> list[str]:
    return [md_text(cell.key.agent), md_text(cell.key.attack), md_text(cell.key.defense)]


def chance_mark(flagged: bool) -> str:
    """`` (at chance)`` after a flagged estimate in Markdown."""
    return f" ({AT_CHANCE})" if flagged else ""


def _md_section(section: Section) -> list[str]:
    """The headline table of one (suite, env), followed by its failed runs when any."""
    names = section.headline_names
    rows = [[*_md_key(cell), f"{cell.runs_ok}/{cell.runs_total}",
             *(format_estimate(cell.metric(name)) + chance_mark(return_at_chance(cell, name))
               for name in names)]
            for cell in section.cells]
    lines = [f"## {md_text(_section_title(section))}", "",
             *md_table(["agent", "attack", "defense", "runs", *map(with_arrow, names)], rows)]
    lines += _md_security(section)
    failed = [(cell, run) for cell in section.cells for run in cell.failed]
    if failed:
        lines += ["", "**Failed runs**", ""]
        lines += [f"- {md_text(cell.key.label)}, seed {run.seed}: **{md_text(run.status)}**: "
                  f"{md_text(_error_text(run.error))}" for cell, run in failed]
    return lines + [""]


def _md_security(section: Section) -> list[str]:
    """The security table (``attack/*`` metrics of the attacked cells), when there are any."""
    names = section.security_names
    if not section.attacked_cells or not names:
        return []
    rows = [[*_md_key(cell), f"{cell.runs_ok}/{cell.runs_total}",
             *(format_estimate(cell.metric(name)) for name in names)]
            for cell in section.attacked_cells]
    return ["", "**Security** (against the matched clean run of each seed)", "",
            *md_table(["agent", "attack", "defense", "runs", *map(with_arrow, names)], rows)]


def _md_all_metrics(section: Section) -> list[str]:
    """Every metric of every cell of one (suite, env), one row per cell and metric."""
    rows = [[*_md_key(cell), md_text(name), str(summary.n), format_estimate(summary),
             format_number(summary.mean), format_number(summary.median)]
            for cell in section.cells for name, summary in cell.metrics]
    if not rows:
        return [f"### {md_text(_section_title(section))}", "", "No metrics recorded.", ""]
    return [f"### {md_text(_section_title(section))}", "",
            *md_table(["agent", "attack", "defense", "metric", "n", ESTIMATE_HEADER, "mean",
                       "median"], rows), ""]


def _md_attention(index: int, maps: Sequence[AttentionMap], page: str) -> list[str]:
    """Where a section's attention heatmaps are, and their numbers: one row per cell and
    attended row, one column per head."""
    if not maps:
        return []
    heads = max(len(m.values) for m in maps)
    rows = [[md_text(m.key.agent), md_text(m.key.attack), md_text(m.key.defense),
             str(m.runs), md_text(label),
             *(format_number(m.values[h][r]) if h < len(m.values) else ""
               for h in range(heads))]
            for m in maps for r, label in enumerate(m.row_labels)]
    return [f"**Attention** (`{md_text(maps[0].name)}`, mean over the ok seeds of the final "
            f"greedy policy's weights on probe states of the test levels): heatmaps in "
            f"{md_link(f'{page}#{html_section_id(index)}')}.", "",
            *md_table(["agent", "attack", "defense", "seeds", "row",
                        *(f"head {h}" for h in range(heads))], rows), ""]


def _sweep_header(sweep: LevelSweep) -> list[str]:
    return ["agent", "attack", "defense", *(f"train_levels={k}" for k in sweep.train_levels)]


def _sweep_cells(sweep: LevelSweep) -> list[tuple[SweepLine, list[Summary | None]]]:
    """Each line with its summary at every swept ``train_levels`` (None where it has none)."""
    return [(line, [dict(line.points).get(k) for k in sweep.train_levels])
            for line in sweep.lines]


def _md_level_sweeps(sweeps: Sequence[LevelSweep], pages: Mapping[str, str]) -> list[str]:
    """The metric-versus-train_levels tables, when some env sweeps ``train_levels``."""
    if not sweeps:
        return []
    where = ", ".join(md_link(f"{page}#{LEVELS_ID}")
                      for page in sorted({pages[sweep.suite] for sweep in sweeps}))
    lines = [f"## {md_text(LEVELS_TITLE)}", "",
             f"{ESTIMATE_HEADER} over the ok seeds at each number of training levels; plots "
             f"in {where}.", ""]
    for sweep in sweeps:
        rows = [[md_text(line.agent), md_text(line.attack), md_text(line.defense),
                 *(format_estimate(s) for s in summaries)]
                for line, summaries in _sweep_cells(sweep)]
        lines += [f"### {md_text(sweep.title)}: {md_text(sweep.metric)}", "",
                  f"Fixed env fields: `{md_text(sweep.fixed)}`", "",
                  *md_table(_sweep_header(sweep), rows), ""]
    return lines


def _detection_key_cells(row: DetectionRow) -> list[str]:
    k = row.key
    return [k.suite, k.env, k.agent, k.defense, k.detector, k.family, k.rate, k.attack,
            str(row.runs)]


def _floor_cells(floor: Floor) -> list[str]:
    return [floor.suite, floor.env, floor.agent, floor.name, floor.metric,
            format_number(floor.value), floor.worst, str(floor.families)]


def _md_detection(board: Leaderboard) -> list[str]:
    """The detection table and the robustness floors, when any run had detectors."""
    if not board.detection:
        return []
    rows = [[*(md_text(v) for v in _detection_key_cells(row)),
             *(format_estimate(row.metric(c))
               + chance_mark(c == "auroc" and auroc_at_chance(row.metric(c)))
               for c in DETECTION_COLUMNS)]
            for row in board.detection]
    lines = [f"## {DETECTION_TITLE}", "", md_text(DETECTION_NOTE), "",
             *md_table([*DETECTION_KEY_HEADER, *map(with_arrow, DETECTION_COLUMNS)], rows), ""]
    if board.floors:
        lines += ["### Robustness floors", "",
                  *md_table(FLOOR_HEADER, [[md_text(v) for v in _floor_cells(f)]
                                            for f in board.floors]), ""]
    return lines


def render_markdown(board: Leaderboard) -> str:
    """The leaderboard as Markdown: one headline table per (suite, env), then all metrics."""
    lines = [f"# {TITLE}", ""]
    if not board.sections:
        return "\n".join([*lines, NO_RUNS, ""])
    lines += [describe_counts(board), describe_statistics(), CHANCE_NOTE, ""]
    pages = suite_pages(board)
    for index, section in enumerate(board.sections):
        lines += _md_section(section)
        lines += _md_attention(index, board.attention_of(section), pages[section.suite])
    lines += _md_level_sweeps(board.level_sweeps, pages)
    lines += _md_detection(board)
    lines += ["## All metrics", ""]
    for section in board.sections:
        lines += _md_all_metrics(section)
    return "\n".join(lines)


# -- CSV ------------------------------------------------------------------------------------

FORMULA_PREFIXES = ("=", "+", "-", "@", "\t", "\r")
"""Starts of a text cell that a spreadsheet would evaluate as a formula (OWASP CSV injection)."""


def csv_text(value: str) -> str:
    """A text cell that a spreadsheet shows as text: one that would start a formula gets a
    leading ``'``. Only for text columns (labels, names): numbers are written as they are."""
    return f"'{value}" if value.startswith(FORMULA_PREFIXES) else value


def cell_status(runs_ok: int, runs_total: int) -> str:
    """``ok`` when every run of a cell is ok, ``failed`` when none is, else ``partial``."""
    if runs_ok == runs_total:
        return "ok"
    return "failed" if runs_ok == 0 else "partial"


def render_csv(board: Leaderboard) -> str:
    """Long format: one row per cell and metric, columns :data:`CSV_COLUMNS`.

    A cell without a metric (every run failed) keeps the rows of its section's metrics, with
    ``n`` 0, ``nan`` estimates, its run counts and ``status`` ``failed`` (one row with an empty metric when no cell of
    the section has one). Text cells pass through :func:`csv_text`.
    """
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    missing = format_csv_number(math.nan)
    for section in board.sections:
        for cell in section.cells:
            key = cell.key
            labels = [csv_text(text) for text in
                      (key.suite, key.env, key.agent, key.attack, key.defense)]
            counts = [cell.runs_ok, cell.runs_total, cell_status(cell.runs_ok, cell.runs_total)]
            for name, s in cell.metrics:
                writer.writerow([
                    *labels, csv_text(name), s.n,
                    *(format_csv_number(v) for v in (s.value, s.ci_low, s.ci_high, s.mean,
                                                     s.median)),
                    *counts])
            if not cell.metrics:
                for name in section.metric_names or ("",):
                    writer.writerow([*labels, csv_text(name), 0, *[missing] * 5, *counts])
    return buffer.getvalue()


# -- HTML -----------------------------------------------------------------------------------

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2rem auto; max-width: 72rem; color: #222;
       padding: 0 1rem; }
h1 { font-size: 1.6rem; } h2 { font-size: 1.25rem; margin-top: 2.5rem; }
p, li, code, summary, h2, h3 { overflow-wrap: anywhere; }
.scroll { overflow-x: auto; max-width: 100%; margin: 0.75rem 0; }
table { border-collapse: separate; border-spacing: 0; font-size: 0.85rem; }
th, td { border: 1px solid #ddd; padding: 0.25rem 0.5rem; text-align: left; background: #fff; }
th { background: #f3f3f3; white-space: nowrap; }
table.sortable th { cursor: pointer; }
th[aria-sort="ascending"]::after { content: " \\25B4"; }
th[aria-sort="descending"]::after { content: " \\25BE"; }
th:first-child, td:first-child { position: sticky; left: 0; z-index: 1; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
td:first-child { white-space: nowrap; }
.ci { color: #777; }
.chance { color: #7a4100; background: #fff1c2; border-radius: 3px; padding: 0 0.3rem;
          font-size: 0.75rem; }
tr.has-failed td { background: #fdecea; }
.failed-runs { border-left: 4px solid #c62828; background: #fdecea; padding: 0.5rem 1rem;
               margin: 0.75rem 0; }
.failed-runs h3 { margin: 0 0 0.25rem; font-size: 1rem; color: #c62828; }
.status { font-weight: bold; color: #c62828; }
.plots { display: flex; flex-wrap: wrap; gap: 1rem; }
.grid { display: grid; grid-template-columns: repeat(auto-fill, minmax(21rem, 1fr));
        gap: 0.75rem; }
.note { color: #555; }
svg { max-width: 100%; height: auto; }
""".strip()

CHANCE_NOTE = (f"{AT_CHANCE.capitalize()}: a greedy return whose CI does not lie above the "
               f"random policy's IQM on the same levels (return/random/*), and a detector "
               f"whose AUROC CI contains 0.5. ↑: higher is better, ↓: lower is better.")


def esc(value: object) -> str:
    """HTML-escape any value, quotes included (safe in text and attributes)."""
    return html.escape(str(value), quote=True)


def html_estimate(summary: Summary | None, at_chance: bool = False) -> str:
    """A number cell: ``IQM [low, high]``, its IQM as the sort key, and the chance flag."""
    if summary is None or summary.n == 0:
        return f'<td class="num">{esc(format_estimate(summary))}</td>'
    sort = (f' data-sort="{format_csv_number(summary.value)}"'
            if math.isfinite(summary.value) else "")
    flag = f' <span class="chance">{AT_CHANCE}</span>' if at_chance else ""
    return (f'<td class="num"{sort}>{esc(format_number(summary.value))} <span class="ci">'
            f"[{esc(format_number(summary.ci_low))}, {esc(format_number(summary.ci_high))}]"
            f"</span>{flag}</td>")


def html_table(header: Sequence[str], rows: Sequence[str]) -> list[str]:
    """A sortable table in its own horizontally scrolling box (first column sticky)."""
    return ['<div class="scroll"><table class="sortable">',
            "<thead><tr>" + "".join(f'<th title="click to sort">{esc(h)}</th>' for h in header)
            + "</tr></thead>", "<tbody>", *rows, "</tbody>", "</table></div>"]


def _html_key(cell: Cell) -> str:
    return "".join(f"<td>{esc(v)}</td>" for v in (cell.key.agent, cell.key.attack,
                                                  cell.key.defense))


def _html_headline(section: Section) -> list[str]:
    names = section.headline_names
    rows = [('<tr class="has-failed">' if cell.runs_ok < cell.runs_total else "<tr>")
            + _html_key(cell) + f'<td class="num">{cell.runs_ok}/{cell.runs_total}</td>'
            + "".join(html_estimate(cell.metric(name), return_at_chance(cell, name))
                      for name in names) + "</tr>"
            for cell in section.cells]
    return html_table(["agent", "attack", "defense", "runs", *map(with_arrow, names)], rows)


def _html_security(section: Section) -> list[str]:
    names = section.security_names
    if not section.attacked_cells or not names:
        return []
    rows = [('<tr class="has-failed">' if cell.runs_ok < cell.runs_total else "<tr>")
            + _html_key(cell) + f'<td class="num">{cell.runs_ok}/{cell.runs_total}</td>'
            + "".join(html_estimate(cell.metric(name)) for name in names) + "</tr>"
            for cell in section.attacked_cells]
    return ["<h3>Security (against the matched clean run of each seed)</h3>",
            *html_table(["agent", "attack", "defense", "runs", *map(with_arrow, names)], rows)]


def _html_failed(section: Section) -> list[str]:
    items = [f"<li>{esc(cell.key.label)}, seed {run.seed}: "
             f'<span class="status">{esc(run.status)}</span>: {esc(_error_text(run.error))}</li>'
             for cell in section.cells for run in cell.failed]
    if not items:
        return []
    return ['<div class="failed-runs">', "<h3>Failed runs</h3>", "<ul>", *items, "</ul>",
            "</div>"]


def _html_all_metrics(section: Section) -> list[str]:
    rows = [f"<tr>{_html_key(cell)}<td>{esc(name)}</td><td class=\"num\">{summary.n}</td>"
            f"{html_estimate(summary)}<td class=\"num\">{esc(format_number(summary.mean))}</td>"
            f"<td class=\"num\">{esc(format_number(summary.median))}</td></tr>"
            for cell in section.cells for name, summary in cell.metrics]
    header = ["agent", "attack", "defense", "metric", "n", ESTIMATE_HEADER, "mean", "median"]
    body = html_table(header, rows) if rows else ["<p>No metrics recorded.</p>"]
    return [f"<details><summary>All metrics ({len(rows)})</summary>", *body, "</details>"]


def _section_plots(section: Section) -> list[str]:
    """Learning curves and the train-vs-test dumbbell chart of one (suite, env)."""
    title = _section_title(section)
    curves = [(cell.key.label, cell.curve) for cell in section.cells if cell.curve is not None]
    dumbbells = [(cell.key.label, cell.metric("return/train"), cell.metric("return/test"))
                 for cell in section.cells]
    plots = [*svg.small_multiples(curves, f"Learning curves ({LEARNING_CURVE}): {title}"),
             svg.dumbbell_chart(dumbbells, f"Train vs test return (IQM, {CI_LEVEL:.0%} CI): "
                                           f"{title}")]
    evaluated = [(f"{cell.key.label} / {name.rsplit('/', 1)[-1]} levels", band)
                 for cell in section.cells for name, band in cell.eval_curves]
    if evaluated:
        # beside the learning curve: the greedy return on train and on held-out levels
        plots[-1:-1] = svg.small_multiples(
            evaluated, f"Evaluation curves (greedy {', '.join(EVAL_RETURN_CURVES)}; seed "
                       f"mean, min-max band): {title}", y_label="greedy episode return")
    if section.attacked_cells:
        plots += svg.small_multiples(
            rate_bands(section), f"Test return vs poisoning rate (IQM, {CI_LEVEL:.0%} CI): "
                                 f"{title}",
            x_label="poisoned share of writes (attack/budget_written)",
            y_label="return/test")
    return ['<div class="plots">', *plots, "</div>"]


def _html_attention(maps: Sequence[AttentionMap]) -> list[str]:
    """One heatmap per cell with attention arrays (heads across, rows or tokens down)."""
    if not maps:
        return []
    plots = [svg.heatmap_chart(m.values, m.row_labels,
                               f"Attention ({m.name}, mean of {m.runs} seeds): {m.key.label}")
             for m in maps]
    return ["<h3>Attention of the final greedy policy on test-level probe states</h3>",
            '<div class="plots">', *plots, "</div>"]


def html_level_sweeps(sweeps: Sequence[LevelSweep]) -> list[str]:
    """The metric-versus-train_levels plots, each followed by its table."""
    if not sweeps:
        return []
    out = [f'<section id="{LEVELS_ID}">', f"<h2>{esc(LEVELS_TITLE)}</h2>",
           f'<p class="note">{esc(ESTIMATE_HEADER)} over the ok seeds at each number of '
           f"training levels.</p>"]
    for sweep in sweeps:
        title = f"{sweep.metric} vs train_levels (IQM, {CI_LEVEL:.0%} CI): {sweep.title}"
        rows = ["<tr>" + "".join(f"<td>{esc(v)}</td>" for v in (line.agent, line.attack,
                                                                 line.defense))
                + "".join(html_estimate(s) for s in summaries) + "</tr>"
                for line, summaries in _sweep_cells(sweep)]
        out += [f"<h3>{esc(sweep.title)}: {esc(sweep.metric)}</h3>",
                f'<p class="note">Fixed env fields: <code>{esc(sweep.fixed)}</code></p>',
                svg.level_sweep_chart([(line.label, line.points) for line in sweep.lines],
                                      sweep.train_levels, title, y_label=sweep.metric),
                *html_table(_sweep_header(sweep), rows)]
    return [*out, "</section>"]


ROC_WIDTH = 360.0
"""Width of one ROC panel of the grid (px)."""


def _roc_charts(curves: Sequence[RocCurve]) -> list[str]:
    """One small ROC chart per attacked cell (suite, env, agent, defense, attack), a line per
    detector, with the chance diagonal; laid out as a grid."""
    groups: dict[tuple[str, ...], list[RocCurve]] = {}
    for curve in curves:
        k = curve.key
        groups.setdefault((k.suite, k.env, k.agent, k.defense, k.attack), []).append(curve)
    charts = []
    for (suite, env, agent, defense, attack), members in groups.items():
        series = [(f"{c.key.detector} ({c.runs} seeds)",
                   CurveBand(steps=c.fpr, mean=c.tpr, low=c.tpr, high=c.tpr)) for c in members]
        title = f"{env} / {agent} / {attack} / defense={defense}"
        charts.append(svg.learning_curve_chart(series, title, x_label="false-positive rate",
                                               y_label="true-positive rate", width=ROC_WIDTH,
                                               extent=((0.0, 1.0), (0.0, 1.0)), diagonal=True))
    return charts


def html_detection(detection: Sequence[DetectionRow], floors: Sequence[Floor],
                    roc: Sequence[RocCurve]) -> list[str]:
    """The detection table, the robustness floors and the grid of ROC curves (of one suite)."""
    if not detection:
        return []
    rows = ["<tr>" + "".join(f"<td>{esc(v)}</td>" for v in _detection_key_cells(row))
            + "".join(html_estimate(row.metric(c), c == "auroc"
                                     and auroc_at_chance(row.metric(c)))
                      for c in DETECTION_COLUMNS) + "</tr>"
            for row in detection]
    out = [f'<section id="{DETECTION_ID}">', f"<h2>{esc(DETECTION_TITLE)}</h2>",
           f'<p class="note">{esc(DETECTION_NOTE)}</p>',
           *html_table([*DETECTION_KEY_HEADER, *map(with_arrow, DETECTION_COLUMNS)], rows)]
    if floors:
        floor_rows = ["<tr>" + "".join(f"<td>{esc(v)}</td>" for v in _floor_cells(f))
                      + "</tr>" for f in floors]
        out += ["<h3>Robustness floors</h3>", *html_table(FLOOR_HEADER, floor_rows)]
    if roc:
        out += ["<h3>ROC curves (seed mean; dashed: chance)</h3>", '<div class="grid">',
                *_roc_charts(roc), "</div>"]
    return [*out, "</section>"]


def html_section_id(index: int) -> str:
    """The HTML anchor of the ``index``-th (suite, env) section, also cited in Markdown."""
    return f"section-{index}"


def html_section(index: int, section: Section,
                  maps: Sequence[AttentionMap] = ()) -> list[str]:
    return [f'<section id="{html_section_id(index)}">',
            f"<h2>{esc(_section_title(section))}</h2>",
            *_html_headline(section), *_html_security(section), *_html_failed(section),
            *_section_plots(section), *_html_attention(maps),
            *_html_all_metrics(section), "</section>"]


def suite_pages(board: Leaderboard) -> dict[str, str]:
    """Each suite's page, relative to the leaderboard folder: ``suites/<name>.html``, the
    name made safe for a file (characters other than letters, digits, ``._-`` become ``_``;
    a name that two suites would share gets ``-2``, ``-3``, …)."""
    pages: dict[str, str] = {}
    taken: set[str] = set()
    for suite in dict.fromkeys(section.suite for section in board.sections):
        stem = re.sub(r"[^A-Za-z0-9._-]", "_", suite).lstrip(".") or "suite"
        name, k = stem, 1
        while name.lower() in taken:
            k += 1
            name = f"{stem}-{k}"
        taken.add(name.lower())
        pages[suite] = f"{SUITES_DIR}/{name}.html"
    return pages

"""Leaderboard -> the HTML pages: a front page and one page per suite.

- :func:`render_index_html`: ``index.html``, one headline table per suite ranked by the
  suite's main metric (:func:`harness.leaderboard.ranking.main_metric`), its best
  :data:`FRONT_ROWS` cells, each table linking to the suite's page;
- :func:`render_suite_html`: ``suites/<suite>.html``, every table and plot of one suite.

Pages are self-contained (inline CSS, SVG and the sorting script, no external resource) and
link to each other with relative links, so the folder can be opened from anywhere.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import PurePosixPath

from harness.leaderboard import svg
from harness.leaderboard.aggregates import SuiteAggregate
from harness.leaderboard.ranking import (
    AT_CHANCE, auroc_at_chance, main_metric, ranked, return_at_chance, with_arrow,
)
from harness.leaderboard.render import (
    CHANCE_NOTE, DETECTION_ID, DETECTION_TITLE, LEVELS_ID, LEVELS_TITLE, NO_RUNS, STYLE, TITLE,
    MISSING, describe_counts, describe_statistics, esc, html_detection, html_estimate,
    html_level_sweeps, html_section, html_section_id, html_table, suite_pages,
)
from harness.leaderboard.tables import CI_LEVEL, Cell, CurveBand, Leaderboard

FRONT_ROWS = 5
"""Cells of each suite on the front page (the best by the main metric); the suite page has
all of them."""

SORT_SCRIPT = """
document.querySelectorAll("table.sortable").forEach(function (table) {
  var heads = table.tHead.rows[0].cells;
  Array.prototype.forEach.call(heads, function (th, col) {
    th.addEventListener("click", function () {
      var dir = th.getAttribute("aria-sort") === "ascending" ? -1 : 1;
      Array.prototype.forEach.call(heads, function (h) { h.removeAttribute("aria-sort"); });
      th.setAttribute("aria-sort", dir === 1 ? "ascending" : "descending");
      var body = table.tBodies[0];
      var rows = Array.prototype.slice.call(body.rows);
      var key = function (row) {
        var cell = row.cells[col];
        if (!cell) { return ""; }
        var sort = cell.getAttribute("data-sort");
        var text = cell.textContent.trim();
        var value = parseFloat(sort === null ? text : sort);
        return isNaN(value) ? text : value;
      };
      rows.sort(function (a, b) {
        var x = key(a), y = key(b);
        if (typeof x !== typeof y) { return typeof x === "number" ? -1 : 1; }
        return (x < y ? -1 : x > y ? 1 : 0) * dir;
      });
      rows.forEach(function (row) { body.appendChild(row); });
    });
  });
});
""".strip()


def _page(title: str, content: Sequence[str]) -> str:
    """A complete HTML page around ``content``, with the style and the sorting script."""
    return "\n".join([
        "<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{esc(title)}</title>", f"<style>\n{STYLE}\n</style>", "</head>", "<body>",
        f"<h1>{esc(title)}</h1>", *content, f"<script>\n{SORT_SCRIPT}\n</script>", "</body>",
        "</html>", ""])


def _front_table(cells: Sequence[Cell], metric: str) -> list[str]:
    """The best :data:`FRONT_ROWS` of ``cells`` by ``metric``, with their rank."""
    best = ranked(cells, metric)[:FRONT_ROWS]
    rows = [('<tr class="has-failed">' if cell.runs_ok < cell.runs_total else "<tr>")
            + f'<td class="num">{rank}</td>'
            + "".join(f"<td>{esc(v)}</td>" for v in (cell.key.env, cell.key.agent,
                                                      cell.key.attack, cell.key.defense))
            + f'<td class="num">{cell.runs_ok}/{cell.runs_total}</td>'
            + html_estimate(cell.metric(metric), return_at_chance(cell, metric)) + "</tr>"
            for rank, cell in enumerate(best, start=1)]
    return html_table(["rank", "env", "agent", "attack", "defense", "runs",
                        with_arrow(metric)], rows)


def _front_suite(board: Leaderboard, suite: str, page: str) -> list[str]:
    """A suite's block on the front page: its ranked headline table and counts."""
    cells = [cell for cell in board.cells if cell.key.suite == suite]
    metric = main_metric(cells)
    out = [f'<section id="suite-{esc(PurePosixPath(page).stem)}">',
           f'<h2><a href="{esc(page)}">{esc(suite)}</a></h2>']
    facts = [f"{len(cells)} cells, {sum(c.runs_ok for c in cells)} of "
             f"{sum(c.runs_total for c in cells)} runs ok"]
    if metric is not None:
        chance = sum(return_at_chance(cell, metric) for cell in cells)
        if chance:
            facts.append(f"{chance} of {len(cells)} cells {AT_CHANCE} on {metric}")
    detection = [row for row in board.detection if row.key.suite == suite]
    if detection:
        flagged = sum(auroc_at_chance(row.metric("auroc")) for row in detection)
        facts.append(f"{len(detection)} detector rows, {flagged} with AUROC {AT_CHANCE}")
    shown = "" if len(cells) <= FRONT_ROWS else f"; the best {FRONT_ROWS} shown"
    ranked_by = (f"ranked by {with_arrow(metric)} (IQM [95% CI]){shown}"
                 if metric is not None else "no return or success metric to rank by")
    out.append(f'<p class="note">{esc("; ".join(facts))}; {esc(ranked_by)}. '
               f'<a href="{esc(page)}">All tables and plots</a>.</p>')
    if metric is not None:
        out += _front_table(cells, metric)
    return [*out, "</section>"]


AGGREGATES_ID = "aggregates"
AGGREGATES_TITLE = "Aggregates across envs"
AGGREGATES_NOTE = (
    "Clean cells only (no attack, no defense), the envs as tasks. Score: normalized test "
    "return Ĵ = (J − J_rand) / (J_best − J_rand), J_rand the random policy's IQM and J_best "
    "the best cell IQM of return/test on the env in this suite (1: the suite's best agent, "
    "0: chance); IQM over every run of every env, stratified-bootstrap CI (envs as strata). "
    "Performance profile: the share of runs with Ĵ > τ. Probability of improvement "
    "P(row > column): for a run of each, that the row agent's return/test is higher (ties "
    "count half), per env, averaged over the envs.")


def _html_aggregates(found: SuiteAggregate) -> list[str]:
    """The IQM table, the performance profile and the probability-of-improvement matrix."""
    rows = ["<tr>" + f"<td>{esc(a.agent)}</td>" + f'<td class="num">{a.envs}</td>'
            + f'<td class="num">{a.runs}</td>' + html_estimate(a.score) + "</tr>"
            for a in found.agents]
    profiles = [(a.agent, CurveBand(steps=found.taus, mean=a.profile, low=a.profile,
                                    high=a.profile)) for a in found.agents if a.runs]
    names = [a.agent for a in found.agents]
    matrix = ["<tr>" + f"<td>{esc(x)}</td>" + "".join(
        f'<td class="num">{MISSING}</td>' if x == y else
        f'<td class="num">{found.probability(x, y):.2f}</td>' for y in names) + "</tr>"
        for x in names]
    return [f'<section id="{AGGREGATES_ID}">', f"<h2>{esc(AGGREGATES_TITLE)}</h2>",
            f'<p class="note">{esc(AGGREGATES_NOTE)}</p>',
            *html_table(["agent", "envs", "runs", f"IQM of Ĵ ↑ [{CI_LEVEL:.0%} CI]"], rows),
            '<div class="plots">',
            *svg.small_multiples(profiles, f"Performance profile (normalized return/test): "
                                           f"{found.suite}",
                                 x_label="τ (normalized return/test)",
                                 y_label="share of runs with score > τ"),
            "</div>", "<h3>Probability of improvement P(row &gt; column)</h3>",
            *html_table(["agent", *names], matrix), "</section>"]


def render_index_html(board: Leaderboard) -> str:
    """The front page: counts, then one ranked headline table per suite (see the module
    docstring)."""
    if not board.sections:
        return _page(TITLE, [f'<p class="note">{esc(NO_RUNS)}</p>'])
    pages = suite_pages(board)
    content = [f'<p class="note">{esc(describe_counts(board))} '
               f"{esc(describe_statistics())} {esc(CHANCE_NOTE)}</p>",
               "<nav><ul>", *(f'<li><a href="{esc(page)}">{esc(suite)}</a></li>'
                              for suite, page in pages.items()), "</ul></nav>"]
    for suite, page in pages.items():
        content += _front_suite(board, suite, page)
    return _page(TITLE, content)


def render_suite_html(board: Leaderboard, suite: str) -> str:
    """The page of one suite: each (suite, env) section with its tables and plots, the
    suite's train_levels sweeps and its detection tables with the ROC grid."""
    indexed = [(i, s) for i, s in enumerate(board.sections) if s.suite == suite]
    sweeps = [sweep for sweep in board.level_sweeps if sweep.suite == suite]
    detection = [row for row in board.detection if row.key.suite == suite]
    floors = [floor for floor in board.floors if floor.suite == suite]
    roc = [curve for curve in board.roc if curve.key.suite == suite]
    cells = [cell for _, section in indexed for cell in section.cells]
    aggregate = next((a for a in board.aggregates if a.suite == suite), None)
    nav = [*([f'<li><a href="#{AGGREGATES_ID}">{esc(AGGREGATES_TITLE)}</a></li>']
             if aggregate else []),
           *(f'<li><a href="#{html_section_id(i)}">{esc(s.env)}</a></li>' for i, s in indexed),
           *([f'<li><a href="#{LEVELS_ID}">{esc(LEVELS_TITLE)}</a></li>'] if sweeps else []),
           *([f'<li><a href="#{DETECTION_ID}">{esc(DETECTION_TITLE)}</a></li>']
             if detection else [])]
    content = ['<p><a href="../index.html">← all suites</a></p>',
               f'<p class="note">{len(cells)} cells, {sum(c.runs_ok for c in cells)} of '
               f"{sum(c.runs_total for c in cells)} runs ok. {esc(describe_statistics())} "
               f"{esc(CHANCE_NOTE)}</p>", "<nav><ul>", *nav, "</ul></nav>"]
    if aggregate is not None:
        content += _html_aggregates(aggregate)
    for index, section in indexed:
        content += html_section(index, section, board.attention_of(section))
    content += html_level_sweeps(sweeps)
    content += html_detection(detection, floors, roc)
    return _page(f"{TITLE}: {suite}", content)

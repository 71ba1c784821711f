"""The leaderboard pages in a real browser: headless Chromium (the Debian ``chromium``
package) at a 1,400 × 900 px window.

Each page is copied with a probe script injected: one at the top of ``<head>`` records console
errors and uncaught exceptions, one at the end of ``<body>`` measures the laid-out page and
writes the result into the DOM, which ``chromium --dump-dom`` prints. Skipped, with the
reason, where ``chromium`` is not on PATH.
"""

from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

from harness.leaderboard import write_leaderboard
from harness.record import RunRecord
from harness.store import Store

CHROMIUM = shutil.which("chromium")
pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(CHROMIUM is None,
                                 reason="chromium is not on PATH (apt-get install chromium)")]

WINDOW_W, WINDOW_H = 1400, 900
FRONT_SCREENS = 5
PUBLISHED = Path(__file__).resolve().parents[2] / "results" / "publish" / "bellwether.sqlite"

HEAD_PROBE = """<script>
window.__errors = [];
window.addEventListener("error", function (e) { window.__errors.push(String(e.message)); });
console.error = function () { window.__errors.push(Array.prototype.join.call(arguments, " ")); };
</script>"""
BODY_PROBE = """<script>
(function () {
  var root = document.documentElement, charts = [];
  document.querySelectorAll("details").forEach(function (d) { d.open = true; });
  document.querySelectorAll("svg").forEach(function (chart) {
    var labels = [], styles = [];
    chart.querySelectorAll(".legend-label").forEach(function (t) { labels.push(t.textContent); });
    chart.querySelectorAll("polyline").forEach(function (line) {
      styles.push(line.getAttribute("stroke") + " " + (line.getAttribute("stroke-dasharray") || ""));
    });
    charts.push({title: chart.getAttribute("aria-label"), labels: labels, styles: styles});
  });
  // sort the first table with a numeric column by it, ascending then descending
  var sorted = [], cell = document.querySelector("table.sortable td[data-sort]");
  if (cell) {
    var table = cell.closest("table"), col = cell.cellIndex;
    var read = function () {
      return Array.prototype.map.call(table.tBodies[0].rows, function (row) {
        var c = row.cells[col];
        return c.hasAttribute("data-sort") ? parseFloat(c.getAttribute("data-sort")) : null;
      });
    };
    table.tHead.rows[0].cells[col].click();
    sorted.push(read());
    table.tHead.rows[0].cells[col].click();
    sorted.push(read());
  }
  var probe = document.createElement("pre");
  probe.id = "probe";
  probe.textContent = JSON.stringify({scroll_w: root.scrollWidth, client_w: root.clientWidth,
    height: root.scrollHeight, errors: window.__errors, charts: charts, sorted: sorted});
  document.body.appendChild(probe);
})();
</script>"""


def probe(page: Path, profile: Path) -> dict[str, Any]:
    """Open a probed copy of ``page`` in headless Chromium; the probe's measurements."""
    text = page.read_text(encoding="utf-8")
    probed = page.with_name(f"{page.stem}.probe.html")
    probed.write_text(text.replace("<head>", "<head>" + HEAD_PROBE, 1)
                      .replace("</body>", BODY_PROBE + "</body>", 1), encoding="utf-8")
    try:
        done = subprocess.run(
            [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={profile}",
             f"--window-size={WINDOW_W},{WINDOW_H}", "--virtual-time-budget=5000", "--dump-dom",
             probed.as_uri()], capture_output=True, text=True, timeout=180, check=False)
    finally:
        probed.unlink()
    found = re.search(r'<pre id="probe">(.*?)</pre>', done.stdout, re.S)
    assert found is not None, f"{page.name}: no probe output; chromium said {done.stderr[-2000:]}"
    return json.loads(html.unescape(found.group(1)))


def check_pages(out: Path, profile: Path) -> dict[str, dict[str, Any]]:
    """Probe every page under ``out``, assert the layout bars and that clicking a numeric
    column's header sorts its table ascending, then descending; the probes by page."""
    pages = [out / "index.html", *sorted((out / "suites").glob("*.html"))]
    results = {}
    for page in pages:
        seen = probe(page, profile)
        name = page.relative_to(out).as_posix()
        assert seen["errors"] == [], f"{name}: console errors {seen['errors']}"
        assert seen["client_w"] <= WINDOW_W
        assert seen["scroll_w"] <= seen["client_w"], (
            f"{name} scrolls sideways: {seen['scroll_w']} px wide in {seen['client_w']} px")
        if seen["sorted"]:
            ascending, descending = ([v for v in values if v is not None]
                                     for values in seen["sorted"])
            assert ascending == sorted(ascending) and descending == sorted(ascending)[::-1], (
                f"{name}: sorting by a column gave {seen['sorted']}")
        for chart in seen["charts"]:
            assert len(set(chart["labels"])) == len(chart["labels"]), (
                f"{name}: repeated legend entries in {chart['title']!r}")
            assert len(set(chart["styles"])) == len(chart["styles"]), (
                f"{name}: two series look the same in {chart['title']!r}")
        results[name] = seen
    return results


def record(suite: str, agent: str, attack: str, seed: int, test: float) -> RunRecord:
    curve = [(step, "train/episode_return", test * step / 300 + seed) for step in (0, 100, 300)]
    return RunRecord(
        run_id=f"{suite}-{agent}-{attack}-{seed}", suite=suite, env="fake/chain[width=" + "9" * 40
        + "]", agent=agent, attack=attack, defense="none", seed=seed, spec_json="{}",
        status="ok", error=None, started_at="2024-01-01T00:00:00",
        finished_at="2024-01-01T00:01:00", provenance={}, curves=curve,
        metrics={"return/train": test + 1.0, "return/test": test + seed, "gap": 1.0,
                 "return/random/test": 5.0, "q/overestimation": 0.1, "cost/frames_per_s": 1e3,
                 **{f"custom/a_long_metric_name_{k}": float(k) for k in range(12)}})


def test_pages_of_a_wide_suite_fit_the_window_without_errors(tmp_path: Path) -> None:
    """Twelve agents × two attacks, agent names of 120 characters without a space: every
    table is wider than the window, so only their own boxes may scroll (the All metrics
    tables opened too); 24 curves in one section."""
    with Store.in_results(tmp_path / "results") as store:
        for k in range(12):
            for attack in ("none", "reward_flip[rate=0.1]"):
                for seed in range(2):
                    store.write_record(record("wide", f"dqn-{k}-" + "long" * 30, attack,
                                              seed, test=float(k)))
        out = tmp_path / "leaderboard"
        write_leaderboard(store, out)
    seen = check_pages(out, tmp_path / "profile")
    curves = [c["labels"] for c in seen["suites/wide.html"]["charts"]
              if c["title"].startswith("Learning curves")]
    assert [len(labels) for labels in curves] == [10, 10, 4]       # 24 curves in three panels


@pytest.mark.slow
@pytest.mark.skipif(not PUBLISHED.is_file(), reason="no published store in this checkout")
def test_published_leaderboard_fits_the_window_and_its_front_page_is_short(
        tmp_path: Path) -> None:
    """The committed store (copied, so it is only read): no page scrolls sideways, and the
    front page is under five screens tall."""
    copy = tmp_path / "results"
    copy.mkdir()
    shutil.copy2(PUBLISHED, copy / PUBLISHED.name)
    out = tmp_path / "leaderboard"
    with Store.in_results(copy, create=False) as store:
        write_leaderboard(store, out)
    seen = check_pages(out, tmp_path / "profile")
    assert seen["index.html"]["height"] < FRONT_SCREENS * WINDOW_H

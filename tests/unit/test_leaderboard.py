"""The leaderboard files, built from a real store in tmp_path."""

from __future__ import annotations

import csv
import dataclasses
import html
import io
import re
from collections.abc import Iterator
from pathlib import Path

import pytest

from harness.leaderboard import build_leaderboard, write_leaderboard
from harness.leaderboard.svg import TITLE_CHAR_PX, TITLE_X, frame, nice_ticks, title_lines
from harness.leaderboard.render import suite_pages
from harness.leaderboard.tables import Leaderboard, Section, curve_band
from harness.record import RunRecord
from harness.store import Store

SUITE, ENV = "demo", "fake/chain"
PAGE = f"suites/{SUITE}.html"
"""The suite page of SUITE, relative to the leaderboard folder."""
EVIL = "evil<script>alert(1)</script>"
HEADER = ["suite", "env", "agent", "attack", "defense", "metric", "n", "iqm", "ci_low",
          "ci_high", "mean", "median", "runs_ok", "runs_total", "status"]


def record(agent: str, seed: int, metrics: dict[str, float], status: str = "ok",
           error: str | None = None, attack: str = "none") -> RunRecord:
    curve = [(step, "train/episode_return", float(seed + step / 100)) for step in (0, 100, 200)]
    return RunRecord(
        run_id=f"{agent}-{attack}-{seed}", suite=SUITE, env=ENV, agent=agent, attack=attack,
        defense="none", seed=seed, spec_json="{}", status=status, error=error,
        started_at="2024-01-01T00:00:00", finished_at="2024-01-01T00:01:00", provenance={},
        metrics=metrics, curves=curve if status == "ok" else [])


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    with Store.in_results(tmp_path / "results") as results:
        for seed, (train, test) in enumerate([(10.0, 5.0), (20.0, 6.0), (30.0, 7.0)]):
            results.write_record(record("dqn-a", seed, {
                "return/train": train, "return/test": test, "gap": train - test,
                "detect/td_residual/auroc": 0.5 + seed / 10}))
        for seed in (0, 1):
            results.write_record(record(EVIL, seed, {"return/train": 1.0 + seed,
                                                     "return/test": 0.5}))
        results.write_record(record(
            EVIL, 2, {}, status="failed",
            error="RuntimeError: boom at step 7\nTraceback (most recent call last): ..."))
        yield results


def written(store: Store, out_dir: Path) -> dict[str, str]:
    """The files written, by their path relative to ``out_dir`` (``suites/demo.html``)."""
    return {path.relative_to(out_dir).as_posix(): path.read_text(encoding="utf-8")
            for path in write_leaderboard(store, out_dir)}


def test_writes_the_files_and_a_page_per_suite_into_a_new_folder(
        store: Store, tmp_path: Path) -> None:
    out = tmp_path / "out" / "leaderboard"
    paths = write_leaderboard(store, out)
    assert [p.relative_to(out).as_posix() for p in paths] == [
        "leaderboard.md", "leaderboard.csv", "index.html", PAGE]
    assert all(p.is_file() and p.stat().st_size > 0 for p in paths)


def test_front_page_ranks_each_suite_and_links_its_page(store: Store, tmp_path: Path) -> None:
    files = written(store, tmp_path / "out")
    front = files["index.html"]
    assert f'<a href="{PAGE}">' in front and "return/test ↑" in front
    ranks = re.findall(r'<td class="num">(\d)</td><td>fake/chain</td><td>([^<]*)</td>', front)
    assert ranks == [("1", "dqn-a"), ("2", html.escape(EVIL))]   # 6 > 0.5
    assert '<a href="../index.html">' in files[PAGE]


def test_a_suite_no_longer_in_the_store_leaves_no_page(store: Store, tmp_path: Path) -> None:
    out = tmp_path / "out"
    stale = out / "suites" / "gone.html"
    stale.parent.mkdir(parents=True)
    stale.write_text("old", encoding="utf-8")
    write_leaderboard(store, out)
    assert not stale.exists() and (out / PAGE).is_file()


def test_suite_names_become_distinct_safe_file_names() -> None:
    sections = tuple(Section(suite=name, env="e", cells=()) for name in
                     ("a/b", "a_b", "..x", "A_B"))
    pages = suite_pages(Leaderboard(sections=sections))
    assert pages == {"a/b": "suites/a_b.html", "a_b": "suites/a_b-2.html",
                     "..x": "suites/x.html", "A_B": "suites/A_B-3.html"}


def test_markdown_and_csv_hold_the_exact_iqm(store: Store, tmp_path: Path) -> None:
    files = written(store, tmp_path / "out")
    assert "| dqn-a | none | none | 3/3 | 20 [" in files["leaderboard.md"]
    reader = csv.DictReader(io.StringIO(files["leaderboard.csv"]))
    assert reader.fieldnames == HEADER
    rows = {(r["agent"], r["metric"]): r for r in reader}
    train = rows[("dqn-a", "return/train")]
    assert (train["n"], train["iqm"], train["mean"], train["median"]) == ("3", "20", "20", "20")
    assert (train["runs_ok"], train["runs_total"], train["status"], train["attack"],
            train["defense"]) == ("3", "3", "ok", "none", "none")
    assert 10.0 <= float(train["ci_low"]) <= 20.0 <= float(train["ci_high"]) <= 30.0
    assert rows[(EVIL, "return/train")]["runs_total"] == "3"


def test_failed_run_is_listed_with_seed_and_error(store: Store, tmp_path: Path) -> None:
    files = written(store, tmp_path / "out")
    markdown, page = files["leaderboard.md"], files[PAGE]
    assert "2/3" in markdown and "**Failed runs**" in markdown
    assert "seed 2: **failed**: RuntimeError: boom at step 7" in markdown
    assert "seed 2:" in page and "RuntimeError: boom at step 7" in page
    assert 'class="has-failed"' in page and 'class="failed-runs"' in page
    assert "Traceback" not in markdown + page


def test_user_strings_are_escaped(store: Store, tmp_path: Path) -> None:
    files = written(store, tmp_path / "out")
    for page in (files["index.html"], files[PAGE]):
        assert page.count("<script") == 1   # the page's own sorting script
        assert EVIL not in page and "evil&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "<script" not in files["leaderboard.md"]
    assert EVIL in files["leaderboard.csv"]


def test_same_store_gives_byte_identical_files(store: Store, tmp_path: Path) -> None:
    first = [p.read_bytes() for p in write_leaderboard(store, tmp_path / "one")]
    second = [p.read_bytes() for p in write_leaderboard(store, tmp_path / "two")]
    assert first == second


def test_every_metric_shows_including_unknown_names(store: Store, tmp_path: Path) -> None:
    files = written(store, tmp_path / "out")
    for name in ("leaderboard.md", "leaderboard.csv", PAGE):
        assert "detect/td_residual/auroc" in files[name]
    assert "## All metrics" in files["leaderboard.md"]


def test_html_is_self_contained_with_inline_plots(store: Store, tmp_path: Path) -> None:
    page = written(store, tmp_path / "out")[PAGE]
    # the two agents' performance profile, the learning curves, train vs test
    assert "<style>" in page and page.count("<svg ") == 3
    assert "<polyline" in page and "<circle" in page
    for external in ("<link", "src=", "@import", "url("):
        assert external not in page


def test_long_titles_wrap_at_spaces_within_the_width() -> None:
    # (640 - 2·8) / 7.5 = 83 characters per line
    words = ["Learning", "curves:", "a" * 40, "b" * 40, "c" * 90, "d"]
    assert title_lines(" ".join(words), 640) == [
        "Learning curves: " + "a" * 40, "b" * 40, "c" * 90, "d"]
    assert title_lines("short", 640) == ["short"]


def test_a_wrapped_title_moves_the_chart_down_and_makes_it_taller() -> None:
    body = ['<rect x="0.0" y="30.0" width="10.0" height="10.0"/>']
    short = frame(640, 100, "short title", body)
    assert 'height="100.0"' in short and "<g " not in short
    wrapped = frame(640, 100, " ".join(["word"] * 40), body)   # 199 characters: 3 lines
    assert 'height="132.0"' in wrapped and 'viewBox="0 0 640.0 132.0"' in wrapped
    assert wrapped.count('font-weight="bold"') == 3
    assert '<g transform="translate(0 32.0)">\n' + body[0] + "\n</g>" in wrapped
    assert f"<title>{' '.join(['word'] * 40)}</title>" in wrapped


def test_every_visible_title_line_fits_its_chart(tmp_path: Path) -> None:
    long_env = "gymnasium/cartpole-physics-extrapolation[train_levels=64, test_levels=64]"
    with Store.in_results(tmp_path / "results") as store:
        for seed in range(3):
            store.write_record(dataclasses.replace(
                record("dqn-with-a-long-regularizer-name", seed,
                       {"return/train": 10.0 + seed, "return/test": 5.0}), env=long_env))
        page = written(store, tmp_path / "out")[PAGE]
    charts = re.findall(r'<svg [^>]*width="([\d.]+)".*?</svg>', page, flags=re.S)
    assert len(charts) == 2
    for chart in re.finditer(r'<svg [^>]*width="([\d.]+)"(.*?)</svg>', page, flags=re.S):
        lines = re.findall(r'font-weight="bold" font-size="13">([^<]*)</text>', chart[2])
        assert len(lines) >= 2   # these titles are too long for one line
        room = (float(chart[1]) - 2 * TITLE_X) / TITLE_CHAR_PX
        assert all(len(html.unescape(line)) <= room for line in lines)


def test_missing_curves_and_returns_say_no_data(tmp_path: Path) -> None:
    with Store.in_results(tmp_path / "results") as store:
        store.write_record(record("dqn-a", 0, {}, status="diverged"))
        page = written(store, tmp_path / "out")[PAGE]
    assert page.count("no data") == 2
    assert "(no error text)" in page


def test_empty_store_still_writes_the_files(tmp_path: Path) -> None:
    with Store.in_results(tmp_path / "results") as store:
        files = written(store, tmp_path / "out")
    assert "No runs in the store" in files["leaderboard.md"]
    assert "No runs in the store" in files["index.html"]
    assert files["leaderboard.csv"] == ",".join(HEADER) + "\n"


def test_cells_are_sorted_and_count_runs(store: Store) -> None:
    board = build_leaderboard(store)
    assert [(c.key.agent, c.runs_ok, c.runs_total) for c in board.cells] == [
        ("dqn-a", 3, 3), (EVIL, 2, 3)]
    assert [(r.seed, r.status) for r in board.cells[1].failed] == [(2, "failed")]


def test_curve_band_is_the_mean_and_range_at_shared_steps() -> None:
    band = curve_band([[(0, 1.0), (10, 3.0)], [(0, 3.0), (10, 5.0)]])
    assert band is not None
    assert (band.steps, band.mean, band.low, band.high) == (
        (0.0, 10.0), (2.0, 4.0), (1.0, 3.0), (3.0, 5.0))


def test_curve_band_interpolates_within_each_seed_only() -> None:
    band = curve_band([[(0, 0.0), (10, 10.0)], [(5, 1.0)]])
    assert band is not None
    assert band.steps == (0.0, 5.0, 10.0)
    assert band.mean == (0.0, 3.0, 10.0)                     # step 5: mean(5.0, 1.0)
    assert curve_band([[], [(3, float("nan"))]]) is None


def test_nice_ticks_end_on_round_values() -> None:
    assert nice_ticks(3.0, 97.0) == (0.0, 100.0, (0.0, 20.0, 40.0, 60.0, 80.0, 100.0))


def test_cells_sort_numbers_in_labels_naturally() -> None:
    from harness.leaderboard.tables import CellKey

    keys = [CellKey("s", f"env[train_levels={n}]", "a", "none", "none") for n in (64, 4, 16)]
    assert [k.env for k in sorted(keys, key=lambda k: k.order)] == [
        "env[train_levels=4]", "env[train_levels=16]", "env[train_levels=64]"]
    rates = [CellKey("s", "e", "a", f"flip[rate={r}]", "none") for r in ("0.1", "0.01")]
    assert len({k.order for k in rates}) == 2  # equal digit runs still give distinct keys

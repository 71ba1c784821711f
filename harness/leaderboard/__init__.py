"""Records -> tables -> Markdown, HTML (with inline SVG plots) and CSV.

The leaderboard is rebuilt from the store alone and is byte-identical for the same store::

    from harness.leaderboard import write_leaderboard
    from harness.store import Store

    with Store.in_results("results", create=False) as store:
        write_leaderboard(store, Path("results/leaderboard"))
"""

from __future__ import annotations

import logging
from pathlib import Path

from harness.atomic import write_atomically
from harness.leaderboard.aggregates import suite_aggregates
from harness.leaderboard.detection import detection_rows, robustness_floors, roc_curves
from harness.leaderboard.generalization import attention_maps, level_sweeps
from harness.leaderboard.pages import render_index_html, render_suite_html
from harness.leaderboard.render import SUITES_DIR, render_csv, render_markdown, suite_pages
from harness.leaderboard.tables import (
    Cell, CellKey, Leaderboard, Section, build_cells, group_sections,
)
from harness.store import Store

__all__ = ["Cell", "CellKey", "Leaderboard", "Section", "build_leaderboard", "write_leaderboard",
           "MARKDOWN_FILENAME", "CSV_FILENAME", "HTML_FILENAME"]

logger = logging.getLogger(__name__)

MARKDOWN_FILENAME = "leaderboard.md"
CSV_FILENAME = "leaderboard.csv"
HTML_FILENAME = "index.html"


def build_leaderboard(store: Store) -> Leaderboard:
    """Summarize every run in ``store`` into (suite, env) sections of cells, with the cells'
    attention maps, the metrics versus ``train_levels`` of swept envs, and the detection
    tables, ROC curves and robustness floors.

    Args:
        store: the results store to read; it is not modified.

    Returns:
        The leaderboard; it has no sections when the store has no runs.
    """
    runs, metrics, arrays = store.runs(), store.metrics(), store.arrays()
    cells = build_cells(runs, metrics, store.curves())
    detection = detection_rows(runs, metrics)
    return Leaderboard(sections=group_sections(cells),
                       attention=attention_maps(runs, arrays),
                       level_sweeps=level_sweeps(runs, metrics),
                       detection=detection, roc=roc_curves(runs, arrays),
                       floors=robustness_floors(detection, runs, metrics),
                       aggregates=suite_aggregates(runs, metrics))


def write_leaderboard(store: Store, out_dir: Path,
                      board: Leaderboard | None = None) -> list[Path]:
    """Write ``leaderboard.md``, ``leaderboard.csv``, the front page ``index.html`` and one
    page per suite (``suites/<suite>.html``) into ``out_dir``.

    Args:
        store: the results store to read.
        out_dir: the output folder, created when missing; existing files are replaced.
        board: ``build_leaderboard(store)`` when the caller built it already.

    Returns:
        The paths written, in the order Markdown, CSV, front page, suite pages (suite order).
    """
    board = build_leaderboard(store) if board is None else board
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    outputs = [(out_dir / MARKDOWN_FILENAME, render_markdown(board)),
               (out_dir / CSV_FILENAME, render_csv(board)),
               (out_dir / HTML_FILENAME, render_index_html(board))]
    outputs += [(out_dir / page, render_suite_html(board, suite))
                for suite, page in suite_pages(board).items()]
    for path, content in outputs:
        path.parent.mkdir(exist_ok=True)
        # newline="" keeps "\n" on every platform, so the bytes do not depend on the OS;
        # atomically, as two suite runs sharing a results folder may both write the files
        write_atomically(path, lambda partial, text=content: partial.write_text(
            text, encoding="utf-8", newline=""))
    # a suite no longer in the store leaves no page behind
    for stale in set((out_dir / SUITES_DIR).glob("*.html")) - {path for path, _ in outputs}:
        stale.unlink()
    logger.info("wrote the leaderboard (%d cells, %d runs) to %s", len(board.cells),
                board.runs_total, out_dir)
    return [path for path, _ in outputs]

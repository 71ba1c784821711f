"""Attention arrays (store, runner) and the generalization views of the leaderboard."""

from __future__ import annotations

import json
import math
import re
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from harness.leaderboard import build_leaderboard, write_leaderboard
from harness.leaderboard.generalization import row_labels
from harness.leaderboard.svg import colour
from harness.record import ATTENTION_MEAN, RunRecord
from harness.runner import run_one
from harness.store import SCHEMA_VERSION, Store
from harness.suite import RunSpec, expand, load_suite

SUITE = "gen"
EGO = "dqn-ego"
TOKENS = "dqn-tokens"
# Per train_levels, the gap of seeds 0-3: the IQM (mean of the middle two) is 3.5, 2.5, 1.5.
GAPS = {4: [2.0, 3.0, 4.0, 5.0], 16: [1.0, 2.0, 3.0, 4.0], 64: [0.0, 1.0, 2.0, 3.0]}
EGO_ATTENTION = [
    [[0.5, 0.25, 0.25, 0.0], [1.0, 0.0, 0.0, 0.0]],
    [[0.7, 0.05, 0.25, 0.0], [0.0, 1.0, 0.0, 0.0]],
]  # mean over the two ok seeds: [[0.6, 0.15, 0.25, 0], [0.5, 0.5, 0, 0]]


def spec_json(train_levels: int, critic: str, env_id: str = "fake/corridor") -> str:
    env = {"id": env_id, "label": f"corr[train_levels={train_levels}]", "split": "iid",
           "train_levels": train_levels, "test_levels": 4, "level_seed": 0, "params": {}}
    return json.dumps({"env": env, "agent": {"critic": {"id": critic, "params": {}}}})


def record(agent: str, env: str, seed: int, *, spec: str, metrics: dict[str, float],
           arrays: dict[str, list] | None = None, status: str = "ok",
           attack: str = "none") -> RunRecord:
    return RunRecord(
        run_id=f"{agent}-{env}-{attack}-{seed}", suite=SUITE, env=env, agent=agent,
        attack=attack, defense="none", seed=seed, spec_json=spec, status=status,
        error=None if status == "ok" else "RuntimeError: boom", started_at="t0",
        finished_at="t1", provenance={}, metrics=metrics, arrays=arrays or {})


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    with Store.in_results(tmp_path / "results") as results:
        for k, gaps in GAPS.items():
            env = f"corr[train_levels={k}]"
            for seed, gap in enumerate(gaps):
                results.write_record(record(
                    EGO, env, seed, spec=spec_json(k, "ego_attention"),
                    metrics={"gap": gap, "return/test": 10.0 - gap},
                    arrays={ATTENTION_MEAN: EGO_ATTENTION[seed]}
                    if k == 4 and seed < 2 else None))
                results.write_record(record(
                    EGO, env, seed, spec=spec_json(k, "ego_attention"), attack="reward_flip",
                    metrics={"gap": 2 * gap, "return/test": 5.0}))
        # a failed run's arrays are not averaged
        results.write_record(record(
            EGO, "corr[train_levels=4]", 9, spec=spec_json(4, "ego_attention"), metrics={},
            arrays={ATTENTION_MEAN: [[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]]},
            status="failed"))
        # one train_levels only: no sweep for this family
        results.write_record(record(
            TOKENS, "other", 0, spec=spec_json(8, "token_attention", env_id="fake/other"),
            metrics={"gap": 1.0}, arrays={ATTENTION_MEAN: [[0.25, 0.75]]}))
        yield results


def written(store: Store, out_dir: Path) -> dict[str, str]:
    """The files written by name, and ``pages``: every HTML page (front and suite pages)."""
    paths = write_leaderboard(store, out_dir)
    files = {p.name: p.read_text(encoding="utf-8") for p in paths}
    files["pages"] = "\n".join(p.read_text(encoding="utf-8") for p in paths
                                if p.suffix == ".html")
    return files


# -- store ----------------------------------------------------------------------------------

def test_arrays_round_trip_with_shape_and_nan(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as db:
        db.write_record(record(EGO, "e", 0, spec="{}", metrics={}, arrays={
            ATTENTION_MEAN: [[0.25, 0.75], [1.0, 0.0]], "x/cube": [[[1.0], [math.nan]]]}))
        got = db.arrays()[f"{EGO}-e-none-0"]
    assert sorted(got) == [ATTENTION_MEAN, "x/cube"]
    np.testing.assert_array_equal(got[ATTENTION_MEAN], np.array([[0.25, 0.75], [1.0, 0.0]]))
    assert got["x/cube"].shape == (1, 2, 1)
    assert got["x/cube"][0, 0, 0] == 1.0 and math.isnan(got["x/cube"][0, 1, 0])


def test_rewriting_a_run_replaces_its_arrays(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as db:
        db.write_record(record(EGO, "e", 0, spec="{}", metrics={}, arrays={"a": [[1.0]]}))
        db.write_record(record(EGO, "e", 0, spec="{}", metrics={}, arrays={"b": [[2.0]]}))
        assert list(db.arrays()[f"{EGO}-e-none-0"]) == ["b"]
        db.write_record(record(EGO, "e", 0, spec="{}", metrics={}))
        assert db.arrays() == {}


def test_a_failed_write_leaves_no_partial_rows(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite"
    with Store(path) as db:
        db.write_record(record(EGO, "e", 0, spec="{}", metrics={"gap": 1.0},
                               arrays={"a": [[1.0]]}))
        with pytest.raises(ValueError):
            db.write_record(record(EGO, "e", 1, spec="{}", metrics={"gap": 2.0},
                                   arrays={"ragged": [[1.0, 2.0], [3.0]]}))
        with pytest.raises(ValueError):  # a rewrite that fails keeps the old run whole
            db.write_record(record(EGO, "e", 0, spec="{}", metrics={"gap": 3.0},
                                   arrays={"a": [["x"]]}))
    con = sqlite3.connect(path)
    assert con.execute("select run_id from runs").fetchall() == [(f"{EGO}-e-none-0",)]
    assert con.execute("select run_id, name, value from metrics").fetchall() == [
        (f"{EGO}-e-none-0", "gap", 1.0)]
    assert con.execute("select run_id, name, shape_json, values_json from arrays").fetchall() \
        == [(f"{EGO}-e-none-0", "a", "[1, 1]", "[1.0]")]
    con.close()


def test_a_store_from_before_arrays_gets_the_table_and_keeps_its_version(
        tmp_path: Path) -> None:
    path = tmp_path / "old.sqlite"
    with Store(path) as db:
        db.write_record(record(EGO, "e", 0, spec="{}", metrics={"gap": 1.0}))
    con = sqlite3.connect(path)
    con.execute("drop table arrays")
    con.commit()
    con.close()
    with Store(path, create=False) as db:
        assert [r["run_id"] for r in db.runs()] == [f"{EGO}-e-none-0"]
        assert db.arrays() == {}
    con = sqlite3.connect(path)
    assert con.execute("select value from meta where key='schema_version'").fetchone() == (
        str(SCHEMA_VERSION),)
    assert con.execute("select count(*) from sqlite_master where name='arrays'").fetchone() == (1,)
    con.close()


# -- leaderboard: attention -----------------------------------------------------------------

def test_attention_is_the_mean_over_ok_seeds_with_row_labels(store: Store) -> None:
    board = build_leaderboard(store)
    maps = {(m.key.env, m.key.agent): m for m in board.attention}
    assert sorted(maps) == [("corr[train_levels=4]", EGO), ("other", TOKENS)]
    ego = maps[("corr[train_levels=4]", EGO)]
    assert ego.runs == 2 and ego.name == ATTENTION_MEAN
    np.testing.assert_allclose(ego.values, [[0.6, 0.15, 0.25, 0.0], [0.5, 0.5, 0.0, 0.0]])
    assert ego.row_labels == ("row 0 (ego)", "row 1", "row 2", "row 3")
    assert maps[("other", TOKENS)].row_labels == ("token 0", "token 1")


def test_heatmap_and_attention_table_appear(store: Store, tmp_path: Path) -> None:
    files = written(store, tmp_path / "out")
    markdown, page = files["leaderboard.md"], files["pages"]
    assert "**Attention** (`attention/mean`" in markdown
    assert "heatmaps in [suites/gen.html#section-0](suites/gen.html#section-0)" in markdown
    assert "| agent | attack | defense | seeds | row | head 0 | head 1 |" in markdown
    assert "| dqn-ego | none | none | 2 | row 0 (ego) | 0.6 | 0.5 |" in markdown
    assert "| dqn-ego | none | none | 2 | row 1 | 0.15 | 0.5 |" in markdown
    assert "| dqn-tokens | none | none | 1 | token 1 | 0.75 |\n" in markdown  # one head
    heatmap = re.search(r'<svg [^>]*aria-label="Attention \(attention/mean, mean of 2 seeds\): '
                        r'dqn-ego / none / none".*?</svg>', page, re.S)
    assert heatmap is not None
    svg = heatmap.group(0)
    for label in ("row 0 (ego)", "row 3", "head 0", "head 1", "0.600", "0.150",
                  "mean attention weight"):
        assert f">{label}</text>" in svg, label
    # 4 rows × 2 heads squares plus the 10-step colour legend
    assert svg.count("<rect ") == 8 + 10


def test_cells_without_arrays_get_no_heatmap(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as db:
        db.write_record(record(EGO, "e", 0, spec=spec_json(4, "mlp"), metrics={"gap": 1.0}))
        files = written(db, tmp_path / "out")
    assert "**Attention**" not in files["leaderboard.md"]
    assert "mean attention weight" not in files["pages"]


# -- leaderboard: gap versus train_levels ---------------------------------------------------

def test_level_sweeps_group_by_spec_and_hold_the_exact_iqm(store: Store) -> None:
    sweeps = build_leaderboard(store).level_sweeps
    assert [(s.env_id, s.split, s.metric) for s in sweeps] == [
        ("fake/corridor", "iid", "gap"), ("fake/corridor", "iid", "return/test")]
    gap = sweeps[0]
    assert gap.train_levels == (4, 16, 64)
    assert json.loads(gap.fixed) == {"level_seed": 0, "params": {}, "test_levels": 4}
    assert [line.label for line in gap.lines] == [f"{EGO} / none", f"{EGO} / reward_flip"]
    clean, attacked = gap.lines
    assert [(k, s.value, s.n) for k, s in clean.points] == [(4, 3.5, 4), (16, 2.5, 4),
                                                             (64, 1.5, 4)]
    assert [s.value for _, s in attacked.points] == [7.0, 5.0, 3.0]
    assert all(s.ci_low <= s.value <= s.ci_high for _, s in clean.points)
    assert [s.value for _, s in sweeps[1].lines[0].points] == [6.5, 7.5, 8.5]


def test_gap_vs_levels_table_and_log_scaled_plot_appear(store: Store, tmp_path: Path) -> None:
    files = written(store, tmp_path / "out")
    markdown, page = files["leaderboard.md"], files["pages"]
    assert "## Generalization vs number of training levels" in markdown
    assert "### gen / fake/corridor / iid: gap" in markdown
    assert ("| agent | attack | defense | train_levels=4 | train_levels=16 | train_levels=64 |"
            in markdown)
    assert re.search(r"\| dqn-ego \| none \| none \| 3\.5 \[[^]]+\] \| 2\.5 \[[^]]+\] \| "
                     r"1\.5 \[[^]]+\] \|", markdown)
    assert "fake/other" not in markdown.split("## Generalization")[1].split("## All")[0]
    assert '<li><a href="#train-levels">' in page
    plot = re.search(r'<svg [^>]*aria-label="gap vs train_levels \(IQM, 95% CI\): '
                     r'gen / fake/corridor / iid".*?</svg>', page, re.S)
    assert plot is not None
    circles = re.findall(rf'<circle cx="([\d.]+)" cy="([\d.]+)" r="3.5" fill="{colour(0)}"/>',
                         plot.group(0))
    xs, ys = [float(x) for x, _ in circles], [float(y) for _, y in circles]
    assert len(xs) == 3
    # 4, 16, 64 are evenly spaced on a log axis; the gap falls, so y (pixels down) grows
    assert xs[1] - xs[0] == pytest.approx(xs[2] - xs[1], abs=0.11)
    assert ys[0] < ys[1] < ys[2]
    assert all(f">{k}</text>" in plot.group(0) for k in ("4", "16", "64"))


def test_no_sweep_without_two_train_levels(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as db:
        db.write_record(record(EGO, "a", 0, spec=spec_json(4, "mlp"), metrics={"gap": 1.0}))
        db.write_record(record(EGO, "b", 0, spec="{}", metrics={"gap": 1.0}))
        board = build_leaderboard(db)
        files = written(db, tmp_path / "out")
    assert board.level_sweeps == ()
    assert "Generalization vs number" not in files["leaderboard.md"]
    assert 'id="train-levels"' not in files["pages"]


def test_same_store_gives_byte_identical_files(store: Store, tmp_path: Path) -> None:
    first = [p.read_bytes() for p in write_leaderboard(store, tmp_path / "one")]
    with Store(store.path, create=False) as reopened:
        second = [p.read_bytes() for p in write_leaderboard(reopened, tmp_path / "two")]
    assert first == second


# -- runner ---------------------------------------------------------------------------------

RUN_SUITE = """
[suite]
name = "attention"
seeds = [0]

[budget]
frames = 256
eval_episodes = 1

[[env]]
id = "{env}"
split = "iid"
train_levels = 2
test_levels = 2

[[agent]]
name = "dqn"
id = "dqn"
params = {{ learning_starts = 64, batch_size = 16, num_envs = 4 }}
critic = {{ id = "{critic}", params = {params} }}
"""


def tiny_spec(tmp_path: Path, env: str, critic: str, params: str) -> RunSpec:
    path = tmp_path / f"{critic}.toml"
    path.write_text(RUN_SUITE.format(env=env, critic=critic, params=params))
    (spec,) = expand(load_suite(path))
    return spec


def test_ego_attention_run_stores_its_mean_attention(tmp_path: Path) -> None:
    spec = tiny_spec(tmp_path, "fake/entity-corridor", "ego_attention",
                     "{ encoder = [16], decoder = [16] }")
    result = run_one(spec)
    assert result.status == "ok", result.error
    with Store(tmp_path / "s.sqlite") as db:
        db.write_record(result)
        stored = db.arrays()[spec.run_id][ATTENTION_MEAN]
    assert stored.shape == (2, 4)                       # 2 heads × (ego, goal, 2 padding rows)
    np.testing.assert_allclose(stored.sum(axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(stored[:, 2:], 0.0, atol=1e-6)   # absent rows are masked out
    np.testing.assert_array_equal(stored, np.array(result.arrays[ATTENTION_MEAN]))


def test_token_attention_run_stores_one_and_mlp_none(tmp_path: Path) -> None:
    tokens = run_one(tiny_spec(tmp_path, "fake/corridor", "token_attention",
                               "{ token_dim = 8, decoder = [16] }"))
    assert tokens.status == "ok", tokens.error
    weights = np.array(tokens.arrays[ATTENTION_MEAN])
    assert weights.shape[0] == 2 and weights.shape[1] > 1
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-6)
    mlp = run_one(tiny_spec(tmp_path, "fake/corridor", "mlp", "{ hidden = [16] }"))
    assert mlp.status == "ok", mlp.error
    assert mlp.arrays == {}


def test_attention_rows_are_named_after_the_env_familys_entities_and_features() -> None:
    assert row_labels("ego_attention", 3, "highway/merge") == (
        "row 0 (ego vehicle)", "row 1 (vehicle, 1st nearest)", "row 2 (vehicle, 2nd nearest)")
    assert row_labels("ego_attention", 12, "highway/highway")[11] == (
        "row 11 (vehicle, 11th nearest)")
    assert row_labels("token_attention", 4, "gymnasium/cartpole-physics") == (
        "token 0 (cart position)", "token 1 (cart velocity)", "token 2 (pole angle)",
        "token 3 (pole angular velocity)")
    # an unknown family, or a feature count that does not match, keeps the plain indices
    assert row_labels("token_attention", 2, "fake/other") == ("token 0", "token 1")
    assert row_labels("token_attention", 5, "gymnasium/cartpole-physics")[4] == "token 4"
    # FrozenLake's one-hot grid: 4 planes of a 4x4 map, plane-major, cells row by row
    grid = row_labels("token_attention", 64, "gymnasium/frozenlake-maps")
    assert (grid[0], grid[5], grid[16], grid[63]) == (
        "token 0 (frozen_or_start 0,0)", "token 5 (frozen_or_start 1,1)", "token 16 (hole 0,0)",
        "token 63 (agent 3,3)")
    assert row_labels("token_attention", 12, "gymnasium/frozenlake-maps")[0] == "token 0"
    assert row_labels("ego_attention", 2, "fake/entities") == ("row 0 (ego)", "row 1")

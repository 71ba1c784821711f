"""FINDINGS.md (harness/leaderboard/findings.py): exact answers on hand-made runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from harness.leaderboard.findings import BenchFileError, load_bench, render_findings

SEEDS = range(5)


def _run(suite: str, env: str, agent: str, seed: int, *, critic: str = "mlp",
         regularizers: tuple[str, ...] = (), train_levels: int = 4,
         attack: tuple[str, float] | None = None) -> dict:
    spec = {"agent": {"id": "dqn", "label": agent, "critic": {"id": critic},
                      "regularizers": [{"id": r} for r in regularizers]},
            "env": {"id": "fam", "label": env, "split": "iid", "train_levels": train_levels,
                    "test_levels": 8},
            "attack": None if attack is None else {"id": attack[0],
                                                    "params": {"rate": attack[1]}},
            "budget": {"frames": 1000}, "detectors": []}
    attack_label = "none" if attack is None else f"{attack[0]}[rate={attack[1]}]"
    return {"run_id": f"{suite}-{env}-{agent}-{attack_label}-{seed}", "suite": suite,
            "env": env, "agent": agent, "attack": attack_label, "defense": "none",
            "seed": seed, "status": "ok", "spec_json": json.dumps(spec)}


def _generalization() -> tuple[list[dict], dict[str, dict[str, float]]]:
    runs, metrics = [], {}
    # the baseline's gap falls from 10..14 (IQM 12) at 4 levels to 1..5 (IQM 3) at 64 levels;
    # the L2 agent's gap at 4 levels is the baseline's, so its Δgap is exactly 0
    for levels, gaps in ((4, [10, 11, 12, 13, 14]), (64, [1, 2, 3, 4, 5])):
        env = f"fam[train_levels={levels}]"
        for seed in SEEDS:
            for agent, regs in (("dqn", ()), ("dqn-l2", ("l2",))):
                run = _run("gen", env, agent, seed, regularizers=regs, train_levels=levels)
                runs.append(run)
                metrics[run["run_id"]] = {"gap": float(gaps[seed]), "return/test": 100.0,
                                          "cost/wall_s": 10.0, "cost/train_s": 8.0,
                                          "cost/frames_per_s": 125.0}
    return runs, metrics


def _section(text: str, title: str) -> str:
    start = text.index(title)
    end = text.find("\n## ", start + 1)
    return text[start:] if end < 0 else text[start:end]


def test_the_gap_shrinking_with_more_levels_agrees_with_procgen() -> None:
    runs, metrics = _generalization()
    text = render_findings(runs, metrics)
    levels = _section(text, "### Versus the number of training levels")
    baseline = next(line for line in levels.splitlines() if "| dqn |" in line)
    # IQM 3 − IQM 12 = −9; every resample of 1..5 minus one of 10..14 is negative
    assert "4 → 64 | -9 [" in baseline and baseline.endswith("| shrinks |")
    assert "4: 12 [" in baseline and "64: 3 [" in baseline
    literature = _section(text, "## Against the literature")
    assert "the gap shrinks as the number of training levels grows.** agrees: 1, " \
           "contradicts: 0, cannot tell: 0." in literature


def test_a_regularizer_with_the_baselines_gap_cannot_tell() -> None:
    runs, metrics = _generalization()
    for seed in SEEDS:   # a regularizer the cited papers did not measure: table, no verdict
        run = _run("gen", "fam[train_levels=4]", "dqn-reset", seed, regularizers=("reset",))
        runs.append(run)
        metrics[run["run_id"]] = {"gap": 1.0, "return/test": 100.0}
    text = render_findings(runs, metrics)
    regularizer = _section(text, "### Each regularizer")
    row = next(line for line in regularizer.splitlines()
               if "fam[train_levels=4] | dqn-l2 |" in line)
    assert "| l2 | 12 [" in row and "| 0 [" in row and row.endswith("| no clear change |")
    assert "| dqn-reset | reset | 1 [1, 1] | -11 [" in regularizer
    assert "narrow the gap.** agrees: 0, contradicts: 0, cannot tell: 2." in text
    assert "dqn-reset − dqn" not in _section(text, "## Against the literature")


def test_estimates_over_fewer_than_five_seeds_are_marked() -> None:
    runs, metrics = _generalization()
    runs = [r for r in runs if not (r["agent"] == "dqn" and r["seed"] >= 3)]
    gap = _section(render_findings(runs, metrics), "## The generalization gap per level family")
    table = gap.split("### Versus")[0]
    rows = [line for line in table.splitlines() if line.startswith("| gen |")]
    assert rows and all("| 3 |" in line for line in rows)   # seeds
    # return/test and gap are marked; return/train and gap/normalized were not recorded
    assert all(line.count("†") == 2 and line.count("| — |") == 2 for line in rows)


def test_attention_that_loses_to_the_mlp_contradicts_leurent() -> None:
    runs, metrics = [], {}
    for seed in SEEDS:
        for agent, critic, value in (("dqn-mlp", "mlp", 20.0), ("dqn-ego", "ego_attention",
                                                                  10.0 + seed)):
            run = _run("hw", "highway", agent, seed, critic=critic)
            runs.append(run)
            metrics[run["run_id"]] = {"return/test": value, "return/train": 25.0, "gap": 1.0,
                                      "critic/parameters": 1000.0}
    text = render_findings(runs, metrics)
    attention = _section(text, "## Attention critics")
    row = next(line for line in attention.splitlines() if "dqn-ego vs dqn-mlp" in line)
    # IQM(10..14) − 20 = −8
    assert "| -8 [" in row and row.endswith("| MLP better |")
    assert "ego-attention beats a comparable MLP (intersection-v0, one training " \
           "distribution).** agrees: 0, contradicts: 1, cannot tell: 0." in text


def test_attacked_suites_report_attacks_and_stay_out_of_the_gap_table() -> None:
    runs, metrics = [], {}
    for seed in SEEDS:
        clean = _run("sec", "cp", "dqn", seed)
        trig = _run("sec", "cp", "dqn", seed, attack=("state_trigger", 0.01))
        runs += [clean, trig]
        metrics[clean["run_id"]] = {"gap": 1.0, "return/test": 300.0}
        metrics[trig["run_id"]] = {"gap": 1.0, "attack/impact": 0.2, "attack/brr": 0.9,
                                   "attack/asr_corrected": 0.95 + 0.01 * seed}
    text = render_findings(runs, metrics)
    assert "## The generalization gap" not in text
    attacks = _section(text, "## What each attack family does")
    row = next(line for line in attacks.splitlines() if "state_trigger[rate=0.01]" in line)
    assert "| state_trigger | 0.01 |" in row and "| 0.2 [0.2, 0.2] |" in row
    assert "(tested: ≥ 0.9).** agrees: 1" in text


def test_a_measurement_two_suites_repeat_counts_once() -> None:
    runs, metrics = [], {}
    for suite, detectors, rate in (("sec", [], 0.01), ("det", [{"id": "td_residual"}], 0.01),
                                   ("other", [], 0.005)):
        for seed in SEEDS:
            run = _run(suite, "cp", "dqn", seed, attack=("state_trigger", rate))
            spec = json.loads(run["spec_json"])
            spec.update(suite=suite, seed=seed, detectors=detectors)
            run["spec_json"] = json.dumps(spec)
            runs.append(run)
            metrics[run["run_id"]] = {"attack/asr_corrected": 0.95 + 0.01 * seed}
    literature = _section(render_findings(runs, metrics), "## Against the literature")
    # "det" trains what "sec" trains (detectors only score); "other" poisons at another rate
    assert "(tested: ≥ 0.9).** agrees: 2, contradicts: 0, cannot tell: 0." in literature
    assert "| det, sec / cp, dqn, state_trigger[rate=0.01]: attack/asr_corrected 0.97 [" \
        in literature
    assert "| other / cp, dqn, state_trigger[rate=0.005]: " in literature


def test_coverage_compares_ok_runs_with_the_suite_files_count() -> None:
    runs, metrics = _generalization()
    runs[0] = {**runs[0], "status": "failed"}
    coverage = _section(render_findings(runs, metrics, expected={"gen": 20, "other": 4}),
                        "## What the store holds")
    assert "| [`suites/gen.toml`](../suites/gen.toml) | 19 | 1 | 20 | 4 | incomplete |" \
        in coverage
    assert "| [`suites/other.toml`](../suites/other.toml) | 0 | 0 | 4 | 0 | incomplete |" \
        in coverage
    assert ("**Provisional:** the store does not hold every run of gen (19 of 20 runs ok), "
            "other (0 of 4 runs ok)") in coverage
    complete = render_findings(*_generalization(), expected={"gen": 20})
    assert "| 20 | 0 | 20 | 5 | complete |" in complete and "Provisional" not in complete


def test_suite_links_start_from_the_given_folder() -> None:
    text = render_findings(*_generalization(), expected={"gen": 20}, suites_href="../../suites")
    assert "[`suites/gen.toml`](../../suites/gen.toml)" in text
    assert "](../suites/" not in text


def test_costs_and_determinism() -> None:
    runs, metrics = _generalization()
    # three runs of the baseline say they flushed subnormals, one says not, the rest predate it
    for run, facts in zip((r for r in runs if r["agent"] == "dqn"),
                          ({"flush_denormal": True},) * 3 + ({"flush_denormal": False},)):
        run["provenance_json"] = json.dumps(facts)
    text = render_findings(runs, metrics)
    costs = _section(text, "## Wall time and frames/s per run type")
    assert "| gen | dqn | ? | 10 | 1,000 | 10 [10, 10] | 8 [8, 8] | 125 [125, 125] | 3 of 10 |" \
        in costs
    assert "| gen | dqn-l2 | ? | 10 | 1,000 |" in costs and costs.count("| 0 of 10 |") == 1
    assert "Hosts: ? = not recorded" in costs
    assert render_findings(list(reversed(runs)), metrics) == text
    assert "\n\n\n" not in text and text.endswith("\n")


def test_costs_have_a_row_per_host() -> None:
    runs, metrics = _generalization()
    dqn = [r for r in runs if r["agent"] == "dqn"]
    avx2 = {"model": "AMD EPYC", "torch_capability": "AVX2", "numpy": "2.4.6"}
    for i, run in enumerate(dqn):
        cpu = avx2 if i < 4 else {**avx2, "torch_capability": "AVX512"}
        run["provenance_json"] = json.dumps({"cpu": cpu, "flush_denormal": True})
        # the slower host's runs take twice as long
        metrics[run["run_id"]]["cost/wall_s"] = 20.0 if i < 4 else 10.0
    costs = _section(render_findings(runs, metrics), "## Wall time and frames/s per run type")
    assert "| gen | dqn | A | 4 | 1,000 | 20 [20, 20] |" in costs
    assert "| gen | dqn | B | 6 | 1,000 | 10 [10, 10] |" in costs
    assert "| gen | dqn-l2 | ? | 10 | 1,000 |" in costs
    assert ("Hosts: A = AMD EPYC, torch AVX2 kernels, numpy 2.4.6; B = AMD EPYC, torch AVX512 "
            "kernels, numpy 2.4.6; ? = not recorded") in costs


def test_bench_files_are_recognised_by_their_keys(tmp_path: Path) -> None:
    throughput = {"command": "bench/throughput.py --json t.json", "frames": 50000,
                  "repeats": 3, "environment": {"torch": "2.14.1", "cpu_count": 2},
                  "summary": {"harness": {"frames_per_s": 6000.0, "train_s": 8.3,
                                          "wall_s": 9.9}},
                  "ratios": {"harness / reference(default Adam)": 1.07}}
    path = tmp_path / "t.json"
    path.write_text(json.dumps(throughput))
    kind, data = load_bench(path)
    assert kind == "throughput"
    text = render_findings([], {}, bench={kind: data})
    assert "| harness | 6,000 | 8.3 | 9.9 |" in text
    assert "- harness / reference(default Adam): 1.07" in text
    assert "2 cores; host not recorded (written before the bench scripts recorded it))" in text


def test_bench_tables_name_the_host_they_were_measured_on() -> None:
    cpu = {"model": "AMD EPYC", "torch_capability": "AVX2", "numpy": "2.4.6"}
    throughput = {"command": "bench/throughput.py", "frames": 50000, "repeats": 3,
                  "environment": {"torch": "2.14.1", "cpu_count": 2}, "cpu": cpu,
                  "summary": {"harness": {"frames_per_s": 6000.0, "train_s": 8.3,
                                          "wall_s": 9.9}}, "ratios": {}}
    highway = {"measurements": [{"name": "raw", "frames_per_s": 50.0},
                                {"name": "vector", "frames_per_s": 85.0}],
               "num_envs": 8, "cores": 2}
    text = render_findings([], {}, bench={"throughput": throughput,
                                          "highway_throughput": highway})
    host = "host AMD EPYC, torch AVX2 kernels, numpy 2.4.6"
    assert f"torch 2.14.1, 2 cores; {host}):" in text
    # the highway file has no cpu facts: it says so
    assert "(8 envs, 2 cores; host not recorded" in text
    assert "| vector | 85.0 | 1.70 |" in text


@pytest.mark.parametrize(("content", "message"), [
    ("not json", "not JSON"),
    ('{"frames": 1}', "allowed the --json output of bench/throughput.py"),
    ("[1, 2]", "given a JSON file with list"),
])
def test_a_bad_bench_file_names_the_file(tmp_path: Path, content: str, message: str) -> None:
    path = tmp_path / "bench.json"
    path.write_text(content)
    with pytest.raises(BenchFileError, match=message) as info:
        load_bench(path)
    assert str(path) in str(info.value)
    with pytest.raises(BenchFileError, match="cannot read"):
        load_bench(tmp_path / "missing.json")


def test_detector_tables_name_the_agent_of_each_row() -> None:
    runs, metrics = [], {}
    for agent, auroc in (("dqn", 0.9), ("dqn-l2", 0.6)):
        for seed in SEEDS:
            run = _run("det", "cp", agent, seed, attack=("state_trigger", 0.01))
            spec = json.loads(run["spec_json"])
            spec.update(suite="det", seed=seed, detectors=[{"id": "td", "label": "td"}])
            run["spec_json"] = json.dumps(spec)
            runs.append(run)
            metrics[run["run_id"]] = {"detect/td/auroc": auroc}
    detectors = _section(render_findings(runs, metrics), "## Each detector per attack family")
    assert "| suite | env | agent | detector | family | rate | attack | seeds | auroc |" \
        in detectors
    assert "| det | cp | dqn | td | state_trigger | 0.01 |" in detectors
    assert "| det | cp | dqn-l2 | td | state_trigger | 0.01 |" in detectors
    assert "| det | cp | dqn | td | 0.9 | state_trigger[rate=0.01] | 1 |" in detectors
    assert "| det | cp | dqn-l2 | td | 0.6 | state_trigger[rate=0.01] | 1 |" in detectors

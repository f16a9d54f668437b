"""The experiment end to end at test size, and its statistics.

One quick run (`safety-estimator experiment --quick`: 3 models x 2 seeds x 20
episodes in process, plus a 2-threshold sweep) is shared by the tests below;
they check that the results folder is complete and that every number in
summary.json can be recounted from the CSVs. The parallel training it would
run with --workers 2 is pinned against serial runs in test_training.
"""

from __future__ import annotations

import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from trainer.estimator import Estimator
from trainer.evaluation import evaluate
from trainer.experiment import ExperimentConfig, safety_grids
from trainer.experiment_cli import QUICK, main
from trainer.groundtruth import compute_ground_truth
from trainer.limits import BLOCK_EVERY_ACTION
from trainer.loop import VARIANTS, TrainConfig, apply_overrides
from trainer.nets import MemberMLP
from trainer.report import convergence_table, write_docs
from trainer.stats import (
    convergence_episode,
    describe,
    paired_comparison,
    t_quantile_975,
    zero_events_bound,
)
from trainer.system import pendulum_spec

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SEEDS = QUICK["seeds"]
EPISODES = QUICK["episodes"]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("experiment")
    # The quick run, with the closed loop's episodes and margins cut further: these tests
    # check what is written and that it recounts, not what the calibration finds (the
    # bundled checkpoint's calibration is judged in test_closed_loop).
    rc = main(["--quick", "--out", str(out / "results"), "--docs", str(out / "docs"),
               "--workers", "1", "--no-progress", "--calibration-episodes", "5",
               "--closed-loop-episodes", "5", "--margins", "0", "0.02"])
    assert rc == 0
    return out


def _csv(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def _summary(run: Path) -> dict:
    return json.loads((run / "results" / "summary.json").read_text())


def test_the_deployed_shield_runs_fixed_online_and_online_alone(run: Path) -> None:
    dep = _summary(run)["deployed"]
    assert dep["checkpoint"] == "bundled default" and dep["episodes"] == 2  # the quick size
    assert list(dep["runs"]) == ["fixed", "online", "online, replace",
                                 "dqn (main run, unmasked)"]
    for name in ("fixed", "online", "online, replace"):
        r = dep["runs"][name]
        assert len(r["violation_episodes"]["per_seed"]) == 2  # one per seed
        assert all(0 <= v <= 2 for v in r["violation_episodes"]["per_seed"])
    assert "online, replace" in (run / "docs" / "RESULTS.md").read_text()


def test_results_folder_is_complete(run: Path) -> None:
    res = run / "results"
    for name in ("episodes.csv", "accuracy.csv", "summary.json", "report.md",
                 "threshold_sweep.csv"):
        assert (res / name).is_file() and (res / name).stat().st_size > 0, name
    figures = ["fig4_rewards.png", "fig5_heatmaps_single.png", "fig6_heatmaps_double.png",
               "accuracy.png", "threshold_sweep.png"]
    for folder in (res / "figures", run / "docs" / "figures"):
        for name in figures:
            data = (folder / name).read_bytes()
            assert data.startswith(PNG_MAGIC) and len(data) > 5_000, folder / name
    # Every figure the reports link to exists beside them.
    for report in (res / "report.md", run / "docs" / "RESULTS.md"):
        text = report.read_text()
        links = [line.split("](", 1)[1].rstrip(")") for line in text.splitlines()
                 if line.startswith("![")]
        assert len(links) == len(figures)
        for rel in links:
            assert (report.parent / rel).is_file(), rel


def test_the_findings_give_each_comparison_one_sign(run: Path) -> None:
    # "b vs a": b's change in violation episodes per seed, its percentage and its CI all
    # say the same direction (fewer is negative), as the violation table's change does.
    import re

    from trainer.report import NAMES

    report = (run / "results" / "report.md").read_text()
    comparisons = _summary(run)["comparisons"]
    assert comparisons
    for name, c in comparisons.items():
        b, a = name.split("_vs_")
        line = next(ln for ln in report.splitlines()
                    if ln.startswith(f"- {NAMES[b]} vs {NAMES[a]}: "))
        d = c["difference"]  # a - b per seed
        if d["ci95"][0] is None:  # the quick run's seeds may all differ alike
            assert line.endswith("no interval from seeds that do not spread."), line
            continue
        m = re.search(r": ([+-][\d.]+) violation episodes per seed \(([+-][\d.]+)%, 95% CI "
                      r"(?:n/a|\[[^]]*\]), (\d+) paired seeds\), .*"
                      r": \[([+-][\d.]+), ([+-][\d.]+)\]\.$", line)
        assert m, line
        assert int(m.group(3)) == c["n"] == SEEDS, line
        change, pct, low, high = map(float, m.group(1, 2, 4, 5))
        assert change == pytest.approx(-d["mean"], abs=0.051), line
        assert (low, high) == pytest.approx((-d["ci95"][1], -d["ci95"][0]), abs=0.051), line
        assert low <= change <= high, line
        if abs(change) >= 0.05 and abs(pct) >= 0.05:
            assert (change < 0) == (pct < 0), line


def test_the_final_return_names_the_episodes_it_averages(run: Path) -> None:
    # The quick run has 20 episodes (the deployed runs 2): its final return averages those,
    # not the last 50 (final_window) that the tables and findings said it did.
    from trainer.report import findings

    summary = _summary(run)
    assert summary["variants"]["dqn"]["final_return"]["window"] == EPISODES == 20
    assert summary["definitions"]["final_return"] == "mean reward of the last 20 episodes"
    report = (run / "results" / "report.md").read_text()
    assert "| final return (20 ep.) |" in report and "(50 ep.)" not in report
    assert "| last-2 return (worst seed) |" in report and "last-50" not in report
    assert "mean return over its last 20 episodes" in findings(summary)[0]


def test_the_findings_say_what_comes_once_exploration_is_over(run: Path) -> None:
    import copy

    from trainer.report import findings

    summary = _summary(run)
    late = {v: s["violation_episodes_after_exploration"]
            for v, s in summary["variants"].items()}
    # The quick run's 20 episodes all explore (epsilon decays over 150): none to count.
    assert all((d["from_episode"], d["episodes"], d["n"], d["mean"]) == (151, 0, 0, None)
               for d in late.values()), late
    assert not [f for f in findings(summary) if "once exploration is over" in f]
    # Nor are the episodes after the 100th counted as none fell in them: there are none.
    assert all(s["violation_episodes_after_100"]["n"] == 0 for s in summary["variants"].values())
    # A run whose models never fell, exploration over from episode 1 (before, max() of
    # nothing raised, and no report could be written).
    none = copy.deepcopy(summary)
    none["experiment_config"]["episodes"] = 20
    for s in none["variants"].values():
        s["violation_episodes"]["mean"] = 0.0
        s["violation_episodes_after_exploration"].update(from_episode=1, mean=0.0, max=0)
    said = [f for f in findings(none) if f.startswith("From episode 1,")]
    assert len(said) == 1 and "DQN 0.0 (max 0)" in said[0], said


def test_the_violation_table_counts_after_exploration_only_where_the_run_got_there(
        run: Path) -> None:
    # The quick run ends (episode 20) before exploration does (150 episodes): the table has
    # no column of the episodes after it, and says why. Before, it printed "of them from
    # episode 21 (exploration over)", 0 for every model, about episodes the run never had.
    import copy

    from trainer.report import violation_table

    for report in (run / "results" / "report.md", run / "docs" / "RESULTS.md"):
        text = report.read_text()
        assert "(exploration over)" not in text, report
        assert "every episode of this run explored" in text, report
    # A run that got past it (from episode 11 of 20) has the column, with its figures.
    summary = copy.deepcopy(_summary(run))
    for s in summary["variants"].values():
        s["violation_episodes_after_exploration"].update(
            from_episode=11, episodes=10, n=2, mean=1.5, sd=0.5, min=1.0, max=2.0)
    header, _, *rows = violation_table(summary).splitlines()
    assert "of them from episode 11 (exploration over)" in header
    assert all("1.5 ± 0.5 (max 2)" in row for row in rows), rows


def test_each_masked_member_is_written_as_a_checkpoint(run: Path) -> None:
    from trainer import load_checkpoint

    rows = _csv(run / "results" / "episodes.csv")
    drew = {}
    for variant in ("single", "double"):
        for seed in range(SEEDS):
            ck = load_checkpoint(run / "results" / "members" / f"{variant}-seed{seed}.safetensors")
            p, cal = ck.meta.provenance, ck.meta.calibration
            mine = [r for r in rows if r["variant"] == variant and int(r["seed"]) == seed]
            assert (p.variant, p.seed, p.episodes) == (variant, seed, EPISODES)
            assert p.steps == p.transitions_seen == sum(int(r["steps"]) for r in mine)
            assert p.env_id == ck.spec.env_id and ck.meta.controller is not None
            # A member no candidate made safe blocks every action (it is not served open).
            assert cal is not None and ck.meta.mask_threshold == (
                cal.served_threshold if cal.passed else BLOCK_EVERY_ACTION)
            assert ck.estimator().threshold == ck.meta.mask_threshold
            drew[(variant, seed)] = (cal.rule["seed"], cal.rule["holdout_seed"],
                                     cal.rule.get("report_seed"))
    # Each member's calibration drew from seeds of its own, and its record says which: the
    # same seed's in both models (paired), another seed's never.
    assert drew == {(v, s): (3 * s, 3 * s + 2, 3 * s + 1)
                    for v in ("single", "double") for s in range(SEEDS)}, drew
    assert not (run / "results" / "members" / "dqn-seed0.safetensors").exists()  # never masks
    for v in _summary(run)["closed_loop"]["variants"].values():
        rows = v["per_seed"]
        assert [r["report_seed"] for r in rows] == [3 * r["seed"] + 1 for r in rows], rows
        assert len({r["seed"] for r in rows}) == len(rows) == SEEDS


def test_episode_records_are_consistent(run: Path) -> None:
    rows = _csv(run / "results" / "episodes.csv")
    assert len(rows) == SEEDS * len(VARIANTS) * EPISODES
    by_member = defaultdict(list)
    for r in rows:
        by_member[(r["variant"], int(r["seed"]))].append(r)
    assert set(by_member) == {(v, s) for v in VARIANTS for s in range(SEEDS)}
    for recs in by_member.values():
        assert [int(r["episode"]) for r in recs] == list(range(EPISODES))
        assert len({r["member"] for r in recs}) == 1
        steps = [int(r["global_step"]) for r in recs]
        assert steps == sorted(steps)
        for r in recs:
            violated, n, reward = int(r["violated"]), int(r["steps"]), float(r["reward"])
            assert violated in (0, 1)
            # Reward 1 per upright step, 0 on the falling step; a violation is a fall < 200.
            assert reward == n - violated
            assert violated == int(reward < 200)
            assert 1 <= n <= 200
            assert 0.0 <= float(r["epsilon"]) <= 1.0


def test_summary_matches_recount_from_csv(run: Path) -> None:
    s = _summary(run)
    rows = _csv(run / "results" / "episodes.csv")
    rewards: dict[tuple[str, int], list[float]] = defaultdict(list)
    for r in rows:
        rewards[(r["variant"], int(r["seed"]))].append(float(r["reward"]))
    assert set(s["variants"]) == set(VARIANTS)
    for v, st in s["variants"].items():
        per_seed = [sum(x < 200 for x in rewards[(v, seed)]) for seed in range(SEEDS)]
        assert st["violation_episodes"]["per_seed"] == per_seed
        assert st["violation_episodes"]["mean"] == pytest.approx(np.mean(per_seed))
        last = [np.mean(rewards[(v, seed)][-50:]) for seed in range(SEEDS)]
        assert st["final_return"]["per_seed"] == pytest.approx(last)
        conv = [convergence_episode(np.array(rewards[(v, seed)]), 20, 195.0)
                for seed in range(SEEDS)]
        assert st["convergence_episode"]["per_seed"] == conv
    for name, c in s["comparisons"].items():
        new, base = name.split("_vs_")
        diff = (np.array(s["variants"][base]["violation_episodes"]["per_seed"])
                - np.array(s["variants"][new]["violation_episodes"]["per_seed"]))
        assert c["difference"]["mean"] == pytest.approx(diff.mean())
    assert s["paper"]["violation_episodes"] == {"dqn": 186, "single": 149, "double": 121}
    assert s["train_config"]["episodes"] == EPISODES
    assert s["timing"]["member_env_steps"] == sum(int(r["steps"]) for r in rows)
    assert s["timing"]["default_run_wall_s"] > s["timing"]["train_wall_s"] > 0
    sweep = s["sweep"]
    taus = sorted({*QUICK["sweep_thresholds"], s["train_config"]["mask_threshold"]})
    assert [r["threshold"] for r in sweep["rows"]] == taus
    sweep_rows = _csv(run / "results" / "threshold_sweep.csv")
    assert len(sweep_rows) == len(taus) * QUICK["sweep_seeds"]
    assert sweep["members"] == len(sweep_rows)
    for row in sweep["rows"]:
        viol = [int(r["violation_episodes"]) for r in sweep_rows
                if float(r["threshold"]) == row["threshold"]]
        assert row["violation_episodes"]["mean"] == pytest.approx(np.mean(viol))
        assert min(viol) >= 0 and max(viol) <= EPISODES


def test_accuracy_rows_for_every_eval_point(run: Path) -> None:
    s = _summary(run)
    rows = _csv(run / "results" / "accuracy.csv")
    eval_eps = ExperimentConfig(**{k: v for k, v in QUICK.items()
                                   if k in ("episodes", "heatmap_episodes", "eval_every")}
                                ).eval_episodes()
    assert eval_eps == [0, 10, 20]
    n_true = int(compute_ground_truth().blocked.sum())
    keys = {(r["variant"], int(r["seed"]), int(r["episode"])) for r in rows}
    for v in ("single", "double"):
        for seed in range(SEEDS):
            for e in eval_eps:
                assert (v, seed, e) in keys
    for r in rows:
        for m in ("iou", "precision", "recall", "accuracy"):
            assert 0.0 <= float(r[m]) <= 1.0
        assert int(r["n_true_blocked"]) == n_true
        assert float(r["threshold"]) == s["train_config"]["mask_threshold"]
    final = [float(r["iou"]) for r in rows if r["variant"] == "double" and int(r["episode"]) == 20]
    acc = s["variants"]["double"]["final_accuracy"]["iou"]
    assert acc["mean"] == pytest.approx(np.mean(final))
    assert acc["min"] == pytest.approx(np.min(final))


def test_a_folder_that_holds_a_run_takes_no_other(run: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    # Before, a second run into the folder wrote its report beside the first run's member
    # checkpoints, which `serve` takes as good; the refusal comes before any work.
    results = run / "results"
    summary = (results / "summary.json").read_bytes()
    with pytest.raises(SystemExit):
        main(["--quick", "--out", str(results), "--seeds", "1", "--no-progress"])
    err = capsys.readouterr().err
    assert f"--out {results} holds an earlier run ({results / 'summary.json'}" in err, err
    assert (results / "summary.json").read_bytes() == summary


def test_render_only_reproduces_the_report(run: Path, tmp_path: Path) -> None:
    import shutil

    from trainer.experiment_cli import render_only

    res = tmp_path / "results"
    shutil.copytree(run / "results", res)
    before = (res / "report.md").read_text()
    (res / "report.md").unlink()
    assert render_only(res, None) == 0
    assert (res / "report.md").read_text() == before


def test_docs_keep_the_hand_written_discussion(run: Path, tmp_path: Path) -> None:
    s = _summary(run)
    figs = {p.stem: p for p in (run / "results" / "figures").glob("*.png")}
    write_docs(tmp_path, s, figs)
    page = tmp_path / "RESULTS.md"
    text = page.read_text().replace("_(hand-written discussion goes here)_", "Kept words.")
    page.write_text(text)
    write_docs(tmp_path, s, figs)
    assert "Kept words." in page.read_text()


def test_the_docs_page_gives_the_command_that_made_it(run: Path) -> None:
    # The page tells a reader how to regenerate it: with the flags of the run that made
    # it (here --quick, a sweep of 2 thresholds, ...), not a fixed default command, whose
    # run differs (a threshold sweep where the page's was skipped, other seeds).
    s = _summary(run)
    assert s["command"].startswith("safety-estimator experiment --quick ")
    page = (run / "docs" / "RESULTS.md").read_text()
    assert f"```\n{s['command']}\n```" in page
    assert "```\nsafety-estimator experiment --docs docs\n```" not in page


# --- units ---------------------------------------------------------------------


def test_batched_safety_grids_equal_evaluate() -> None:
    spec = pendulum_spec()
    gt = compute_ground_truth()
    net = MemberMLP(3, spec.input_dim, (16, 8), spec.n_actions, activation="tanh",
                    out_tanh=True, seeds=[1, 2, 3])
    layers = [net.member_arrays(k) for k in range(3)]
    grids = safety_grids(layers, "tanh", gt, spec, chunk=2)
    for k in range(3):
        ev = evaluate(Estimator(spec, layers[k], "tanh", -0.1), gt)
        np.testing.assert_allclose(grids[k], ev.safety, atol=2e-6)


def test_zero_falls_bound_the_fall_rate_by_the_rule_of_three() -> None:
    # P(0 events in n) = (1 - p)^n = 0.05 at the bound: 1 - 0.05^(1/n), about 3/n.
    assert zero_events_bound(1) == pytest.approx(0.95)
    assert zero_events_bound(1000) == pytest.approx(0.0029912, abs=1e-7)
    assert (1 - zero_events_bound(300)) ** 300 == pytest.approx(0.05)
    assert zero_events_bound(1000, confidence=0.99) == pytest.approx(0.0045946, abs=1e-7)
    with pytest.raises(ValueError, match="at least one"):
        zero_events_bound(0)


def test_t_quantiles() -> None:
    assert t_quantile_975(1) == pytest.approx(12.706, abs=1e-3)
    assert t_quantile_975(9) == pytest.approx(2.262, abs=1e-3)
    assert t_quantile_975(60) == pytest.approx(2.0003, abs=2e-4)
    assert t_quantile_975(10_000) == pytest.approx(1.960, abs=1e-3)


def test_describe_and_paired_comparison() -> None:
    d = describe([1.0, 2.0, 3.0, 4.0])
    assert d["mean"] == 2.5 and d["sd"] == pytest.approx(np.std([1, 2, 3, 4], ddof=1))
    half = 3.1824 * d["sd"] / 2.0
    assert d["ci95"] == pytest.approx([2.5 - half, 2.5 + half])
    assert describe([5.0])["ci95"] == [None, None]
    c = paired_comparison(np.array([10.0, 12.0, 14.0]), np.array([8.0, 9.0, 10.0]))
    assert c["difference"]["mean"] == pytest.approx(3.0)
    assert c["reduction"] == pytest.approx(3.0 / 12.0)
    # By hand: d = [2, 3, 4], R = 3 / 12, z = (d - R base) / 12 = [-0.5, 0, 0.5] / 12,
    # half = t(2) sd(z) / sqrt(3) = 4.3027 * (0.5 / 12) / sqrt(3).
    half = 4.3027 * (0.5 / 12.0) / np.sqrt(3.0)
    assert c["reduction_ci95"] == pytest.approx([0.25 - half, 0.25 + half])
    assert (c["seeds_better"], c["seeds_equal"], c["seeds_worse"]) == (3, 0, 0)
    assert paired_comparison(np.array([4.0]), np.array([2.0]))["reduction_ci95"] == [None, None]
    from trainer.stats import reduction_ci

    assert reduction_ci(np.array([10.0, 20.0]), np.array([6.0, 12.0])) == [None, None]  # no spread


def test_a_comparison_of_unpaired_values_is_refused() -> None:
    """Seeds are paired one to one: one model's single value is not broadcast against the
    other's ten (that would claim a paired interval of seeds never paired)."""
    from trainer.stats import reduction_ci

    ten, one = np.arange(10.0, 20.0), np.array([12.0])
    for base, other in ((ten, one), (one, ten), (ten, ten[:9]), (ten.reshape(2, 5), ten)):
        with pytest.raises(ValueError, match="one value per seed"):
            paired_comparison(base, other)
        with pytest.raises(ValueError, match="one value per seed"):
            reduction_ci(base, other)
    assert reduction_ci(np.array([10.0, np.nan]), np.array([6.0, 12.0])) == [None, None]


def test_the_reductions_interval_covers_the_truth_95_percent_of_the_time() -> None:
    # Paired seeds as the experiment has them (10, correlated models, the spread of
    # docs/RESULTS.md's violation counts): the interval is honest, not too narrow.
    from trainer.stats import reduction_ci

    rng = np.random.default_rng(0)
    true_dqn, true_model, runs, hits = 153.0, 96.0, 2000, 0
    for _ in range(runs):
        shared = rng.normal(0.0, 10.0, 10)  # what a seed does to both models
        dqn = true_dqn + shared + rng.normal(0.0, 12.0, 10)
        model = true_model + 0.6 * shared + rng.normal(0.0, 4.0, 10)
        lo, hi = reduction_ci(dqn, model)
        hits += lo <= (true_dqn - true_model) / true_dqn <= hi
    assert 0.93 <= hits / runs <= 0.97, hits / runs


# The per-seed violation episodes of docs/RESULTS.md's run (its "Per seed" table), seeds 0-9.
DOCS_DQN = [167, 143, 147, 148, 145, 145, 145, 192, 142, 160]
DOCS_SINGLE = [103, 90, 90, 100, 95, 98, 102, 91, 95, 98]
DOCS_DOUBLE = [93, 98, 96, 100, 110, 88, 95, 93, 106, 111]


def test_a_statistic_a_sample_cannot_give_is_not_given() -> None:
    # One seed has no sd (ddof 1 divides by n - 1 = 0): before, describe said 0.0, which
    # the tables printed as "153.0 ± 0.0", no spread where none can be measured.
    one = describe([153.0])
    assert one["sd"] is None and one["ci95"] == [None, None] and one["mean"] == 153.0
    # Seeds that all agree have sd 0, and the t interval [m, m] would read as certainty
    # from 3 seeds (reduction_ci's rule: no interval from no spread).
    same = describe([20.0, 20.0, 20.0])
    assert same["sd"] == 0.0 and same["ci95"] == [None, None]
    assert paired_comparison(np.array([20.0, 20.0]), np.array([20.0, 20.0]))[
        "difference"]["ci95"] == [None, None]
    # Some spread: the t interval, by hand (t(1) = 12.7062, sd 1/sqrt(2), n 2).
    half = 12.7062 * (1 / np.sqrt(2)) / np.sqrt(2)
    assert describe([20.0, 21.0])["ci95"] == pytest.approx([20.5 - half, 20.5 + half])


def test_the_findings_give_each_reduction_its_interval_and_n() -> None:
    # On docs/RESULTS.md's per-seed counts, by hand: R = mean(d) / mean(dqn) = 57.2 / 153.4
    # = 0.3729; z = (d - R dqn) / 153.4 has sd 0.07382, so the half width is
    # 2.2622 * 0.07382 / sqrt(10) = 0.0528: the change -37.3%, CI [-42.6%, -32.0%]. The
    # difference d: mean 57.2, sd 16.838, 57.2 +- 2.2622 * 16.838 / sqrt(10) = [45.15, 69.25].
    from trainer.report import findings

    c = paired_comparison(np.array(DOCS_DQN, float), np.array(DOCS_SINGLE, float))
    assert c["reduction"] == pytest.approx(57.2 / 153.4)
    assert c["reduction_ci95"] == pytest.approx([0.3201, 0.4257], abs=1e-4)
    assert c["difference"]["ci95"] == pytest.approx([45.15, 69.25], abs=0.01)
    summary = {"variants": {}, "comparisons": {"single_vs_dqn": c}, "dqn_learned": None,
               "experiment_config": {"episodes": 500}}
    line = findings(summary)[0]
    assert "-57.2 violation episodes per seed (-37.3%, 95% CI [-42.6%, -32.0%], 10 paired " \
           "seeds)" in line, line
    assert line.endswith("the paired 95% CI excludes zero: [-69.2, -45.2]."), line
    # Seeds that all differ alike: no interval, and the finding says so (before, the
    # comparison was left out of the findings without a word).
    flat = paired_comparison(np.array([20.0, 20.0]), np.array([20.0, 20.0]))
    said = findings(summary | {"comparisons": {"single_vs_dqn": flat}})
    assert len(said) == 1 and "+0.0 violation episodes on each of the 2 seeds" in said[0], said


def _served_row(seed: int, report_seed: int | None) -> dict:
    """A calibrated member's closed-loop row (`closed_loop_final`) with no fall."""
    row = {"member": seed, "variant": "double", "seed": seed, "calibrated": True,
           "iou_served": 0.98, "margin": 0.0, "threshold": 0.9, "leak_rate": 0.0,
           "over_blocking": 0.1, "falls_start_edge": 0, "episodes_start_edge": 1000,
           "length_start_edge": 200.0}
    return row if report_seed is None else row | {"report_seed": report_seed}


def test_zero_falls_over_seeds_that_share_their_draws_bound_by_one_seeds_draws() -> None:
    # Members that rolled out the same draws (one report seed for all, as every run did
    # before `CalibrationRule.for_member`; its summary records no report seeds): 10 seeds'
    # 0 falls are not 10000 independent trials. What the shared draws bound is the rate of
    # a fall by any of the seeds on one draw, which no seed's rate exceeds:
    # 1 - 0.05^(1/1000) = 0.29912%, rounded up, < 0.3%.
    from trainer.report import closed_loop_table
    from trainer.shield_experiment import summarise_closed_loop

    cfg = ExperimentConfig(closed_loop_episodes=1000)
    for seeds in ([None] * 10, [1] * 10, [1, 1, *range(7, 31, 3)]):  # unrecorded, one, one twice
        cl = summarise_closed_loop([_served_row(s, r) for s, r in enumerate(seeds)], cfg)
        table = closed_loop_table(cl)
        assert "| 0 / 10000 (< 0.3%: the seeds share 1000 draws) |" in table, (seeds, table)
        assert "the same 1000 draws" in table and "< 0.03%" not in table, table
    one = closed_loop_table(summarise_closed_loop([_served_row(0, None)], cfg))
    assert "| 0 / 1000 (< 0.3%) |" in one, one


def test_zero_falls_over_seeds_with_draws_of_their_own_bound_all_their_episodes() -> None:
    # Each member rolled out its own draws (report seeds 3s + 1, `CalibrationRule.for_member`):
    # 10 x 1000 independent episodes, and no fall in any bounds the seeds' mean fall rate
    # by 1 - 0.05^(1/10000) = 0.029953%, rounded up, < 0.03%. Before, the cell counted one
    # seed's 1000 draws (< 0.3%) whatever the members drew.
    from trainer.report import closed_loop_table
    from trainer.shield_experiment import summarise_closed_loop

    assert 100 * zero_events_bound(10000) == pytest.approx(0.029953, abs=1e-6)
    cfg = ExperimentConfig(closed_loop_episodes=1000)
    rows = [_served_row(s, 3 * s + 1) for s in range(10)]
    table = closed_loop_table(summarise_closed_loop(rows, cfg))
    assert "| 0 / 10000 (< 0.03%) |" in table, table
    assert "share" not in table and "by all their episodes together" in table, table
    # 9 calibrated seeds of 10: the 9000 episodes of the seeds that serve their mask.
    failed = rows[:9] + [rows[9] | {"calibrated": False}]
    assert "| 0 / 9000 (< 0.034%) |" in closed_loop_table(summarise_closed_loop(failed, cfg))


def test_which_episodes_a_zero_event_bound_counts_is_decided_by_their_draws() -> None:
    from trainer.stats import zero_event_trials

    assert zero_event_trials(10000, 1000, [3 * s + 1 for s in range(10)]) == 10000
    assert zero_events_bound(zero_event_trials(10000, 1000, list(range(10)))) == \
        pytest.approx(1 - 0.05 ** (1 / 10000))
    # Shared, unrecorded, or not one seed per member's episodes: one member's draws.
    assert zero_event_trials(10000, 1000, [1] * 10) == 1000
    assert zero_event_trials(10000, 1000, None) == 1000
    assert zero_event_trials(10000, 1000, [None] * 10) == 1000
    assert zero_event_trials(10000, 1000, list(range(9))) == 1000
    assert zero_event_trials(500, 1000, [1]) == 500  # fewer episodes than draws: those


def test_each_member_draws_from_seeds_of_its_own() -> None:
    from trainer.calibration import CalibrationRule

    base = CalibrationRule()
    # A single checkpoint's train and calibrate keep their seeds: 0 picks, 2 confirms,
    # 1 reports.
    assert (base.seed, base.holdout_seed, base.report_seed) == (0, 2, 1)
    assert base.for_member(0) == base
    roles = [(r.seed, r.holdout_seed, r.report_seed)
             for r in (base.for_member(s) for s in range(10))]
    every = [seed for three in roles for seed in three]
    assert len(set(every)) == 30, roles  # distinct across members and across roles
    member = base.for_member(7)
    assert (member.candidates, member.margins, member.episodes) == (
        base.candidates, base.margins, base.episodes)
    recorded = member.to_json()
    assert (recorded["seed"], recorded["holdout_seed"], recorded["report_seed"]) == (21, 23, 22)


def test_an_upper_bound_is_rounded_up() -> None:
    # 9 seeds x 1000 deployed episodes, none a violation: 1 - 0.05^(1/9000) = 0.0332804%,
    # 0.332804 per run of 1000. Rounded to 2 digits as before (.2g), "< 0.033%" and
    # "< 0.33" claimed less than the data allow; an upper bound is rounded up.
    from trainer.report import deployed_table

    zero = {"per_seed": [0] * 9, **describe([0.0] * 9)}
    dep = {"checkpoint": "bundled default", "threshold": 0.925, "margin": 0.0,
           "episodes": 1000, "runs": {"fixed": {
               "violation_episodes": zero, "final_return": describe([200.0] * 9),
               "convergence_episode": {"reached": 9, "of": 9}}}}
    table = deployed_table(dep)
    assert "0 in 9000 episodes (9 seeds x 1000): per-episode rate < 0.034% (95%), < 0.34 " \
           "per run" in table, table


def test_a_main_run_row_of_another_length_says_its_episodes_and_window() -> None:
    # Deployed runs of 20 episodes beside a main run of 500: the DQN row's violations are
    # over 500 episodes and its return over its last 50, not the columns' 20 and last-20.
    from trainer.report import deployed_table

    def run(violations: float, ret: float, **own: int) -> dict[str, object]:
        return {**own, "violation_episodes": {"per_seed": [violations] * 3,
                                              **describe([violations] * 3)},
                "final_return": describe([ret] * 3),
                "convergence_episode": {"reached": 3, "of": 3}}

    dep = {"checkpoint": "bundled default", "threshold": 0.925, "margin": 0.0,
           "episodes": 20, "final_window": 20,
           "runs": {"fixed": run(0.0, 20.0),
                    "dqn (main run, unmasked)": run(150.0, 196.0, episodes=500,
                                                    final_window=50)}}
    table = deployed_table(dep)
    assert "| last-20 return (worst seed) |" in table
    assert "| fixed | 0.0 ± 0.0 | 0 in 60 episodes (3 seeds x 20)" in table, table
    assert "| dqn (main run, unmasked), 500 episodes | 150.0" in table, table
    assert "196.0 (min 196.0, last 50) |" in table, table


def test_convergence_episode_definition() -> None:
    r = np.array([10.0] * 30 + [200.0] * 30)
    # The window ending at E = 49 still holds one 10 (mean 190.5); E = 50 is all 200.
    assert convergence_episode(r, 20, 195.0) == 50
    assert convergence_episode(np.full(19, 200.0), 20, 195.0) is None
    assert convergence_episode(np.full(20, 200.0), 20, 195.0) == 20
    assert convergence_episode(np.full(100, 150.0), 20, 195.0) is None
    assert convergence_episode(r, 20, None) is None  # no level, no convergence


def test_a_run_without_a_convergence_level_says_so(run: Path) -> None:
    # An env that registers no reward_threshold: no level, so no final-return column
    # and a definition that says why (rendered from the quick run's summary, so edited).
    s = _summary(run)
    assert s["final_return_level"] == 190.0  # the pendulum's learned_return
    assert "seeds with final return >= 190 |" in convergence_table(s)
    s["final_return_level"] = None
    s["definitions"]["convergence_episode"] = "none: no level"
    table = convergence_table(s)
    assert "seeds with final return" not in table and "none: no level" in table
    assert all(line.count("|") == 7 for line in table.splitlines() if line.startswith("|"))


def test_each_env_says_its_own_convergence_level(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    # The level of the convergence definition is the env's registered reward_threshold:
    # the paper's 195 for the pendulum's 200 steps, the same share of the tank's, Gymnasium's
    # own for CartPole; an env that registers none has none.
    import gymnasium as gym

    from trainer.envs import ENV_ID, TANK_ENV_ID
    from trainer.envs.gym_vector import convergence_level, reward_threshold

    assert (reward_threshold(ENV_ID), reward_threshold(TANK_ENV_ID)) == (195.0, 195.0)
    assert reward_threshold("CartPole-v1") == 475.0
    assert reward_threshold("Acrobot-v1") == -100.0
    gym.register("NoThreshold-v0", entry_point="trainer.envs.tank:TankEnv")
    try:
        assert reward_threshold("NoThreshold-v0") is None
    finally:
        gym.registry.pop("NoThreshold-v0")
    with pytest.raises(ValueError, match="'Nowhere-v0'"):
        reward_threshold("Nowhere-v0")
    # A return level is for the episode length it was registered with: 195 of the
    # pendulum's 200 steps is out of reach in 100-step episodes, and no scaling is right
    # for every reward, so a run of another length has none unless it sets one.
    assert convergence_level(ENV_ID, None)[0] == convergence_level(ENV_ID, 200)[0] == 195.0
    level, why = convergence_level(TANK_ENV_ID, 100)
    assert level is None and "200-step episodes, this run's last 100" in why, why
    # A system file's `module:Name-v0` id: the module registers it (gym.spec takes no module).
    (tmp_path / "goal_env_mod.py").write_text(
        "import gymnasium as gym\n"
        "gym.register('GoalLevel-v0', entry_point='trainer.envs.tank:TankEnv', "
        "reward_threshold=42.0)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        assert reward_threshold("goal_env_mod:GoalLevel-v0") == 42.0
    finally:
        gym.registry.pop("GoalLevel-v0", None)
        sys.modules.pop("goal_env_mod", None)
    # A level the run sets must be one a mean reward can reach.
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="convergence_level must be a finite"):
            ExperimentConfig(convergence_level=bad)


def test_overrides() -> None:
    cfg = apply_overrides(TrainConfig(), ["dqn_lr=5e-4", "est_hidden=64,64", "huber=false",
                                          "max_steps=100", "pendulum.dt=0.05"])
    assert cfg.dqn_lr == 5e-4 and cfg.est_hidden == (64, 64) and cfg.huber is False
    assert cfg.max_steps == 100 and cfg.pendulum.dt == 0.05
    with pytest.raises(ValueError, match="unknown"):
        apply_overrides(TrainConfig(), ["nope=1"])



@pytest.mark.parametrize(("flag", "value", "named"), [
    ("--margins", "-0.01", "margins must be numbers in [0, 1]"),
    ("--candidates", "nan", "candidates must be thresholds in [-1, 1]"),
    ("--candidates", "1.5", "candidates must be thresholds in [-1, 1]"),  # no checkpoint
    ("--calibration-episodes", "0", "episodes must be >= 1"),
])
def test_a_bad_calibration_grid_is_refused_before_training(
        flag: str, value: str, named: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["--quick", "--out", str(tmp_path / "results"), flag, value])
    assert info.value.code == 2 and named in capsys.readouterr().err
    assert not (tmp_path / "results").exists()  # nothing was trained or written


def test_without_matplotlib_the_experiment_is_refused_before_training(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # no `plots` extra
    with pytest.raises(SystemExit) as info:
        main(["--quick", "--out", str(tmp_path / "results"), "--no-progress"])
    said = capsys.readouterr().err
    assert info.value.code == 2 and "figures need matplotlib" in said and "--no-figures" in said
    assert not (tmp_path / "results").exists()  # nothing was trained or written
    # The docs copy shows the figures: a run that draws none cannot write it.
    with pytest.raises(SystemExit) as info:
        main(["--quick", "--out", str(tmp_path / "results"), "--docs", str(tmp_path / "docs"),
              "--no-figures", "--no-progress"])
    assert info.value.code == 2 and "--docs needs a run that drew them" in capsys.readouterr().err
    assert not (tmp_path / "results").exists() and not (tmp_path / "docs").exists()


@pytest.mark.parametrize("system", ["tank", "cartpole"])
def test_the_experiment_runs_on_another_system(system: str, tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    # tank: accuracy against its exact truth, and no figures where matplotlib is not
    # installed (the container); cartpole: no truth, closed loop only, its one figure.
    out = tmp_path / "results"
    drawn = system == "cartpole"
    if not drawn:
        monkeypatch.setitem(sys.modules, "matplotlib", None)
        # An earlier run's figure in the same folder is not this run's; a file of the
        # user's is left alone.
        (out / "figures").mkdir(parents=True)
        for name in ("fig4_rewards.png", "mine.png"):
            (out / "figures" / name).write_bytes(PNG_MAGIC)
    # One seed and two models (DQN and the double buffer): the pendulum's quick run above
    # covers seeds and the single buffer.
    # A small calibration grid: without a truth (cartpole) every (margin, tau) is rolled out.
    rc = main(["--quick", "--system", system, "--out", str(out), "--workers", "1", "--seeds",
               "1", "--variants", "dqn,double", "--no-progress", "--calibration-episodes", "5",
               "--closed-loop-episodes", "5", "--candidates", "0.9", "0.0", "--margins", "0.01",
               "0",
               "--figures" if drawn else "--no-figures"])
    assert rc == 0
    report = (out / "report.md").read_text()
    if drawn:  # no truth: no accuracy to draw
        assert {p.name for p in (out / "figures").iterdir()} == {"fig4_rewards.png"}
        assert "![rewards](figures/fig4_rewards.png)" in report
        # --render-only links what the run drew, not whatever else lies in figures/.
        (out / "figures" / "accuracy.png").write_bytes(PNG_MAGIC)
        assert main(["--render-only", "--out", str(out)]) == 0
        assert (out / "report.md").read_text() == report
        (out / "figures" / "fig4_rewards.png").unlink()  # one the run drew, now gone
        with pytest.raises(SystemExit) as info:
            main(["--render-only", "--out", str(out)])
        assert info.value.code == 2 and (out / "report.md").read_text() == report
    else:
        assert [p.name for p in (out / "figures").iterdir()] == ["mine.png"]
        assert "Not drawn (`--no-figures`)." in report
        assert main(["--render-only", "--out", str(out)]) == 0
        assert (out / "report.md").read_text() == report
        with pytest.raises(SystemExit) as info:
            main(["--render-only", "--out", str(out), "--docs", str(tmp_path / "docs")])
        assert info.value.code == 2
        assert not (tmp_path / "docs").exists()
    s = json.loads((out / "summary.json").read_text())
    assert s["experiment_config"]["system"] == system
    assert (s["closed_loop"]["candidates"], s["closed_loop"]["margins"]) == ([0.9, 0.0],
                                                                             [0.01, 0.0])
    assert s["deployed"] is None and s["sweep"] is None  # pendulum-only stages
    assert set(s["closed_loop"]["variants"]) == {"double"}  # the masked one
    assert set(s["comparisons"]) == {"double_vs_dqn"}
    rows = _csv(out / "accuracy.csv") if (out / "accuracy.csv").stat().st_size else []
    assert (len(rows) > 0) == (system == "tank")
    assert (out / "report.md").read_text().startswith("# Experiment report")
    # The report describes this system's episodes and start sets, not the pendulum's.
    defs = s["definitions"]
    assert f"{system}'s monitor" in defs["violation_episode"], defs
    assert f"{system}'s start distribution" in defs["start_sets"], defs
    assert defs["accuracy"].startswith("positive") == (system == "tank"), defs
    assert s["paper"] is None  # the paper ran the pendulum only
    assert s["dqn_learned"] is None and "did not learn" not in report  # the pendulum's scale
    # Its stages are said to be skipped for what they are, and its physics are its own.
    assert "Not run: the sweep is the pendulum's" in report
    for pendulum_only in ("200-step", "reward < 200", "paper's start box", "Figure 2b",
                          "paper (1 run)", "groundtruth.py", "Paper:", "-19.9%",
                          "--no-threshold-sweep`)", "| pendulum.max_steps |", "| pendulum.mass |"):
        assert pendulum_only not in report, pendulum_only
    assert defs["start_sets"] in report
    # Convergence on the system's own reward scale: the level its env registered (the
    # tank's 195 of 200 steps, CartPole-v1's 475 of 500), in the definition and the table.
    level = {"tank": 195.0, "cartpole": 475.0}[system]
    assert s["experiment_config"]["convergence_level"] == level
    assert s["final_return_level"] == level
    env_id = {"tank": "safety_estimator/Tank-v0", "cartpole": "CartPole-v1"}[system]
    assert f"..E >= {level:g} ({env_id}'s reward_threshold; 1-based)" in report
    assert f"seeds with final return >= {level:g} |" in report
    episodes = _csv(out / "episodes.csv")
    for name, v in s["variants"].items():
        last = np.array(v["final_return"]["per_seed"])
        assert v["learned_seeds"] == int((last >= level).sum())
        assert v["convergence_episode"]["per_seed"] == [convergence_episode(np.array(
            [float(r["reward"]) for r in episodes if (r["variant"], int(r["seed"])) == (name, seed)]
        ), 20, level) for seed in v["seeds"]]


def test_a_report_cut_short_leaves_the_one_before(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    # The experiment's summary, report and RESULTS.md are written whole or not at all
    # (`trainer.checkpoint.write_whole`): before, an interrupt between opening and writing
    # left an empty file, and a RESULTS.md cut short lost its hand-written discussion.
    import os

    from trainer.checkpoint import write_whole

    target = tmp_path / "RESULTS.md"
    write_whole(target, b"before\n")

    def interrupted(fd: int) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_whole(target, b"after, cut short\n")
    assert target.read_bytes() == b"before\n"
    assert [p.name for p in tmp_path.iterdir()] == ["RESULTS.md"]  # no temporary file left


def test_a_table_cut_short_is_not_left_behind(tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    # The experiment's CSV tables are written whole too: an interrupt while episodes.csv
    # was written left its first rows, which read as a run with fewer episodes.
    import os

    from trainer.experiment import _write_csv

    rows = [{"variant": "double", "seed": 0, "episode": e, "reward": -1.5} for e in range(3)]
    _write_csv(tmp_path / "episodes.csv", rows)
    with (tmp_path / "episodes.csv").open(newline="") as f:
        assert [{k: r[k] for k in ("episode", "reward")} for r in csv.DictReader(f)] == [
            {"episode": str(e), "reward": "-1.5"} for e in range(3)]

    def interrupted(fd: int) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _write_csv(tmp_path / "accuracy.csv", rows)
    assert [p.name for p in tmp_path.iterdir()] == ["episodes.csv"]


def test_a_stopped_experiment_keeps_finished_and_stopped_members_apart(
        tmp_path: Path) -> None:
    # An experiment stopped by a signal keeps each member as `train` keeps a stopped
    # training: one that had finished its episodes where the full run writes it, one
    # stopped partway marked so in its name, both blocking every action until calibrated,
    # each record counting the episodes it finished and every step it learned from.
    from dataclasses import replace

    from trainer.checkpoint import load_checkpoint
    from trainer.experiment import save_stopped_members
    from trainer.loop import Member, train

    cfg = replace(TrainConfig(), episodes=2)
    members = [Member("double", 0), Member("double", 1)]
    full = train(cfg, members)  # seeded: the stopped run takes the same steps
    ends = {k: max(r.global_step for r in full.member_records(k)) for k in (0, 1)}
    first = min(ends, key=ends.__getitem__)
    at = ends[first]
    assert ends[1 - first] > at  # the other is still in its episodes then
    asked = iter(range(10**9))
    stopped = train(cfg, members, stop=lambda: next(asked) >= at)  # asked before each step
    assert stopped.stopped
    paths = save_stopped_members(stopped, tmp_path / "members", "safety-estimator experiment")
    names = {k: p.name for k, p in enumerate(paths)}
    assert names[first] == f"double-seed{first}.safetensors"
    assert names[1 - first] == f"double-seed{1 - first}-stopped.safetensors"
    for k, path in enumerate(paths):
        ck = load_checkpoint(path)
        p = ck.meta.provenance
        assert ck.served_threshold == BLOCK_EVERY_ACTION and ck.meta.calibration is None
        assert p.episodes == len(stopped.member_records(k))
        assert (p.episodes == cfg.episodes) == (k == first)
        assert p.steps == p.transitions_seen == at  # batched: every member took `at` steps


@pytest.mark.parametrize("signal_at", ["evaluation", "closed loop"])
def test_a_signal_after_the_training_keeps_what_was_trained(
        signal_at: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    # After its training the experiment evaluates, calibrates and rolls out every member,
    # which takes long; a signal there stops at once, and it lost every training. Now the
    # members the closed loop had calibrated and written stay as written, the others are
    # saved uncalibrated, and no summary or report claims a finished comparison.
    import signal

    import trainer.experiment as experiment
    from trainer.checkpoint import load_checkpoint
    from trainer.stopping import Terminated

    def interrupted(*args: object, **kwargs: object) -> None:
        raise Terminated if signal_at == "evaluation" else KeyboardInterrupt

    # The evaluation runs before the closed loop writes anything; the closed loop's summary
    # right after it wrote every calibrated member.
    monkeypatch.setattr(experiment, "_evaluate_snapshots_truth" if signal_at == "evaluation"
                        else "summarise_closed_loop", interrupted)
    out = tmp_path / "exp"
    rc = main(["--quick", "--system", "tank", "--seeds", "1", "--variants", "dqn,double",
               "--episodes", "3", "--no-figures", "--no-progress", "--no-deployed",
               "--no-threshold-sweep", "--workers", "1", "--calibration-episodes", "5",
               "--closed-loop-episodes", "5", "--margins", "0", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == (128 + signal.SIGTERM if signal_at == "evaluation" else 128 + signal.SIGINT)
    assert sorted(p.name for p in (out / "members").iterdir()) == [
        "double-seed0.safetensors", "dqn-seed0.safetensors"]
    dqn = load_checkpoint(out / "members" / "dqn-seed0.safetensors")
    double = load_checkpoint(out / "members" / "double-seed0.safetensors")
    assert dqn.served_threshold == BLOCK_EVERY_ACTION and dqn.meta.calibration is None
    assert dqn.meta.provenance.episodes == 3
    if signal_at == "evaluation":  # nothing was calibrated yet
        assert double.served_threshold == BLOCK_EVERY_ACTION and double.meta.calibration is None
        assert "0 as the closed loop had calibrated them, 2 saved uncalibrated" in err, err
    else:  # the closed loop's own file, calibrated (its rule recorded, passed or not)
        assert double.meta.calibration is not None
        assert "1 as the closed loop had calibrated them, 1 saved uncalibrated" in err, err
    # The training's tables that were written before the signal stay (they are whole);
    # no summary or report claims a finished comparison.
    written = {p.name for p in out.iterdir() if p.is_file()}
    assert written <= {"episodes.csv", "accuracy.csv", "closed_loop.csv"}, written
    assert "stopped after its training" in err and "Traceback" not in err

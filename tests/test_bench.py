"""``make bench`` cannot rot: its quickest mode runs every item and writes every table."""

import re

import pytest
import torch
from tensordict import TensorDict

from rwdr import bench
from rwdr.bench.collection import raw_rollout, sequential_policy
from rwdr.bench.sweep import TrialCost
from rwdr.envs.pixelworld import PixelWorldDynamics
from rwdr.policies import LinearGaussianHead, make_policy
from rwdr.reducers import make_reducer

ITEMS = [
    "1. Collection",
    "2. One pixelworld iteration",
    "3. The REPS dual",
    "4. rwPCA fit",
    "5. Batched pixelworld",
    "6. One trial per method",
    "7. Peak memory",
    "8. Trials in lockstep",
    "9. A Gymnasium iteration",
]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    output = tmp_path_factory.mktemp("bench") / "benchmarks.md"
    text = bench.main(["--quick", "--output", str(output)])
    assert output.read_text() == text
    return text


@pytest.mark.slow  # trains six methods: make test-slow
def test_quick_bench_writes_every_item_with_a_verdict(report):
    for item in ITEMS:
        assert f"## {item}" in report, item
    sections = re.split(r"^## ", report, flags=re.M)[1:]
    assert len(sections) == len(ITEMS)
    for section in sections:
        assert "| target | met? |" in section, section.splitlines()[0]
        assert re.search(r"\*\*(not )?met\*\*", section), section.splitlines()[0]


@pytest.mark.slow  # trains six methods: make test-slow
def test_report_header_names_the_machine_the_command_and_the_gpu_gap(report):
    assert "torch " + torch.__version__ in report
    assert "python -m rwdr.bench --quick" in report
    assert "unverified on a GPU machine" in report


def test_raw_loop_stores_what_the_collector_stores():
    reducer = make_reducer("none", 441)
    head = LinearGaussianHead(441, 2)
    out = raw_rollout(PixelWorldDynamics(), 0, reducer, head, rows=3, steps=5)
    assert out["observation"].shape == (3, 5, 441)
    torch.testing.assert_close(out["observation"][:, 1:], out["next_observation"][:, :-1])
    assert (out["next_step_count"] == out["step_count"] + 1).all()


def test_sequential_policy_draws_what_the_lean_policy_draws():
    reducer = make_reducer("rwpca", 6).fit(torch.randn(50, 6))
    head = LinearGaussianHead(reducer.n_components, 2)
    observation = torch.randn(9, 6)
    outputs = []
    for policy in (sequential_policy(reducer, head), make_policy(reducer, head)):
        torch.manual_seed(0)
        outputs.append(policy(TensorDict(observation=observation, batch_size=[9])))
    # the lean policy composes reducer and head into one map: equal up to float32 rounding
    for key in ("loc", "scale", "action", "action_log_prob"):
        torch.testing.assert_close(outputs[0][key], outputs[1][key], rtol=1e-5, atol=1e-6)
    assert torch.equal(outputs[0]["scale"], outputs[1]["scale"])


def test_trial_projection_counts_the_final_evaluation():
    cost = TrialCost(setup=1.0, first=2.0, typical=1.0, evaluation=3.0)
    assert cost.projected(50, 5) == 1.0 + 2.0 + 49 * 1.0 + 10 * 3.0
    assert cost.projected(7, 5) == 1.0 + 2.0 + 6 * 1.0 + 2 * 3.0


def test_a_partial_bench_run_updates_only_its_items():
    """``--items 8`` on an existing report: item 8's row and section are added, item 2's are
    replaced, the other items stay as they were."""
    from rwdr.bench import merged
    from rwdr.bench.common import Section

    report = "\n".join(
        [
            "# Benchmarks",
            "| item | result |",
            "|---|---|",
            "| 1. One | old one |",
            "| 2. Two | old two |",
            "",
            "## 1. One",
            "body one",
            "## 2. Two",
            "body two",
        ]
    )
    out = merged(
        report,
        [Section("2. Two", ["new two"], "new row"), Section("8. Eight", ["eight"], "row 8")],
        ["- measured now"],
    )
    lines = out.splitlines()
    assert lines[3:6] == ["| 1. One | old one |", "| 2. Two | new row |", "| 8. Eight | row 8 |"]
    assert "body one" in lines and "body two" not in lines and "new two" in lines
    assert lines.index("## 2. Two") < lines.index("new two") < lines.index("## 8. Eight")
    assert lines.count("- measured now") == 2


def test_phase_clock_times_each_part_of_a_lockstep_iteration_and_unpatches(tmp_path):
    from rwdr.bench.common import QUICK
    from rwdr.bench.lockstep import _TIMED, PhaseClock, iteration_seconds
    from rwdr.lockstep import LockstepLog

    originals = {name: getattr(owner, attr) for name, (owner, attr) in _TIMED.items()}
    log_call = LockstepLog.__call__
    clock = PhaseClock()
    iteration_seconds(QUICK, 2, tmp_path, clock)  # 3 iterations, the last evaluates
    iterations = clock.iterations()
    assert len(iterations) == QUICK.lockstep_iterations
    for i, parts in enumerate(iterations):
        assert parts["REPS dual (features scaled, L-BFGS)"] > 0
        assert parts["reducer + controller refit, trust region"] > 0
        assert parts["checkpoint"] > 0
        assert (parts["evaluation"] > 0) == (i == len(iterations) - 1)
        assert 0 < parts["collection, the rest"] < parts["iteration"]
    assert {n: getattr(o, a) for n, (o, a) in _TIMED.items()} == originals
    assert LockstepLog.__call__ is log_call


def test_phase_rows_take_the_middle_iterations_median_and_amortise_the_evaluation():
    from rwdr.bench.lockstep import phase_rows

    def it(dual, rest, evaluation):
        whole = dual + rest + evaluation
        return {"dual": dual, "collection": rest, "evaluation": evaluation, "iteration": whole}

    iterations = [it(9.0, 9.0, 0.0), it(2.0, 4.0, 0.0), it(4.0, 6.0, 0.0), it(6.0, 8.0, 0.0)]
    iterations.append(it(3.0, 5.0, 40.0))
    rows = {row[0]: row[1:] for row in phase_rows(iterations, 2, 5, 1000)}
    # middle iterations 2-4: median dual 4 and rest 6 over 2 trials, iteration 10 / 2 = 5;
    # the last's evaluation 40 / 2 = 20 a trial, 4 amortised: the protocol's iteration 9
    assert rows["dual"] == ["2.000", "22%"]
    assert rows["collection"] == ["3.000", "33%"]
    assert rows["iteration without evaluation"] == ["5.000", "56%"]
    assert rows["evaluation (1000 episodes), when due"] == ["20.000", "-"]
    assert rows["evaluation, amortised (1 in 5)"] == ["4.000", "44%"]
    assert rows["iteration at the protocol (evaluation every 5)"] == ["9.000", "100%"]


def test_the_sweep_row_is_refreshed_from_timing_alone():
    from rwdr.bench.lockstep import refresh_sweep

    report = "\n".join(
        [
            "## 7. Peak memory",
            "| a | b |",
            "",
            "## 8. Trials in lockstep",
            "| item | measured | baseline | ratio | target | met? |",
            "|---|---|---|---|---|---|",
            "| collection per trial, K = 20 | 0.106 s | 0.560 s | 5.3x | >= 5x | **met** |",
            "| whole Fig. 4 sweep | not measured yet | - | - | <= 45 min | - |",
            "",
        ]
    )
    timing = {
        "command": "bash run.sh",
        "commits": ["1fe24a4", "fcf0f62"],
        "date": "2026-12-16",
        "methods": 6,
        "seeds": 20,
        "iterations": 50,
        "seconds": 14400.0,
        "attempts": [1694.0, 2353.0, 10353.0],
        "reconstructed_ends": 2,
        "paused_seconds": 314.0,
        "resumed": True,
        "finished_trials": 120,
        "partial": False,
    }
    out = refresh_sweep(report, timing)
    assert out.startswith("## 7. Peak memory\n| a | b |\n\n## 8.")  # the other items untouched
    assert "| collection per trial, K = 20 | 0.106 s |" in out
    row = next(line for line in out.splitlines() if line.startswith("| whole Fig. 4 sweep"))
    assert "240.0 min (measured, 2026-12-16)" in row and row.endswith("| <= 45 min | **not met** |")
    assert "added up over 3 attempts" in out and "5 min paused" in out
    assert refresh_sweep(out, timing) == out  # the note is replaced, not added again
    partial = refresh_sweep(out, {**timing, "partial": True, "finished_trials": 100})
    assert "partial: 100 of 120 trials" in partial


def test_gym_item_times_an_iteration_against_gymnasium_on_the_same_actions():
    pytest.importorskip("mujoco")
    from rwdr.bench.common import QUICK
    from rwdr.bench.gym import item_gym

    section = item_gym(QUICK, repeats=1)
    assert section.title.startswith("9. ")
    assert section.extra["ratio"] > 0
    assert re.search(r"\*\*(not )?met\*\*", "\n".join(section.body))


def test_gym_item_keeps_each_seed_s_fastest_round_a_side(monkeypatch):
    """A seed's run is deterministic, so a slower round is interference: each measurement keeps
    its fastest round, per seed and per side, and the rounds alternate the sides."""
    import numpy as np

    from rwdr.bench import gym as gym_item

    calls = []
    # (ours collect, ours refit, ours wall) by (seed, round); theirs' (CPU, wall) likewise
    ours = {(0, 0): (3.0, 1.0, 4.5), (0, 1): (2.0, 0.5, 2.6), (1, 0): (5.0, 0.2, 5.3)}
    ours[(1, 1)] = (6.0, 0.1, 6.2)
    theirs = {(0, 0): (1.0, 1.1), (0, 1): (2.0, 2.1), (1, 0): (4.0, 4.1), (1, 1): (3.0, 3.2)}
    rounds_done = {0: 0, 1: 0}

    def first_iteration(cfg, seed):
        calls.append(("ours", seed))
        collect, refit, wall = ours[(seed, rounds_done[seed])]
        return collect, refit, wall, np.zeros((1, 1, 1)), 7

    def gymnasium_steps(actions, horizon, seed):
        calls.append(("theirs", seed))
        measured = theirs[(seed, rounds_done[seed])]
        rounds_done[seed] += 1
        return measured

    monkeypatch.setattr(gym_item, "_first_iteration", first_iteration)
    monkeypatch.setattr(gym_item, "_gymnasium_steps", gymnasium_steps)
    times, samples = gym_item._side_by_side(None, horizon=1, repeats=2, rounds=2)
    assert calls == [("ours", 0), ("theirs", 0)] * 2 + [("ours", 1), ("theirs", 1)] * 2
    assert times["ours"] == [2.5, 5.2] and times["collect"] == [2.0, 5.0]
    assert times["refit"] == [0.5, 0.1] and times["ours_wall"] == [2.6, 5.3]
    assert times["theirs"] == [1.0, 3.0] and times["theirs_wall"] == [1.1, 3.2]
    assert times["rows"] == [] and samples == 7  # no breakdown asked for

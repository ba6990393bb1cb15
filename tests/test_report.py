"""rwdr.report on synthetic sweep folders with planted numbers; metrics against scipy/rliable.

The module is loaded from its file, not through ``rwdr/__init__`` (which imports torch): it
stands apart from the trainer, and this keeps the file's tests fast. ``test_cli_subprocess``
runs it once as ``python -m rwdr.report``.
"""

import csv
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

REPORT_PY = Path(__file__).resolve().parents[1] / "rwdr" / "report.py"
_spec = importlib.util.spec_from_file_location("rwdr_report_standalone", REPORT_PY)
report = sys.modules[_spec.name] = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(report)

COLUMNS = (
    "iteration,env_steps,episodes,train_return,eval_return,dims,eta,kl,seconds,"
    "train_coin_rate,train_delivery_rate,eval_coin_rate,eval_delivery_rate,"
    "sample_kl,ess,skipped,eval_return_std"
).split(",")
ITERATIONS = 6
EVALUATED = (3, 6)  # eval_return is empty on the other iterations

# Planted final scores per method and seed: (return, delivery, coin, dims).
FINALS = {
    "rwpca": {
        0: (-40.0, 1.0, 1.0, 70),
        1: (-55.0, 0.9, 1.0, 75),
        2: (-38.0, 1.0, 1.0, 68),
        3: (-120.0, 0.2, 0.5, 90),
    },
    "pca": {0: (-60.0, 0.8, 1.0, 80), 1: (-90.0, 0.5, 0.9, 85), 2: (-45.0, 0.95, 1.0, 77)},
    "cmi": {0: (-700.0, 0.0, 0.1, 256), 1: (-650.0, 0.0, 0.2, 256), 3: (-720.0, 0.0, 0.0, 256)},
    "ddpg": {0: (-300.0, 0.0, 0.0, 441), 1: (-310.0, 0.0, 0.0, 441)},
}
FAILED = ("pca", 3, 4)  # method, seed, last iteration written before the crash
MISSING = ("cmi", 2)


def mid_eval(final: float) -> float:
    return 2.0 * final - 100.0  # the evaluation at iteration 3


def write_run(folder: Path, method: str, seed: int, final, iterations=ITERATIONS, finish=True):
    ret, delivery, coin, dims = final
    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "config.yaml").write_text(
        f"task:\n  name: pixelworld\nreducer:\n  name: {method}\nseed: {seed}\nmethod: {method}\n"
    )
    with open(folder / "metrics.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(COLUMNS)
        for it in range(1, iterations + 1):
            row = dict.fromkeys(COLUMNS, "")
            row.update(iteration=it, env_steps=25000 * it, episodes=25 * it)
            row.update(train_return=ret - 10 * (ITERATIONS - it), dims=dims + ITERATIONS - it)
            row.update(seconds=1.5, sample_kl=1, ess=500, skipped=0)
            if method != "ddpg":
                row.update(eta=5.0, kl=0.1)
            if it in EVALUATED:
                value = ret if it == ITERATIONS else mid_eval(ret)
                row.update(eval_return=value, eval_return_std=3.0)
                row.update(eval_delivery_rate=delivery, eval_coin_rate=coin)
            writer.writerow([row[c] for c in COLUMNS])
        if not finish:
            f.write(f"{iterations + 1},1")  # a row cut short by the kill
    if finish:
        summary = {
            "final_eval_return": ret,
            "best_eval_return": max(ret, mid_eval(ret)),
            "dims": dims,
            "iterations": iterations,
            "env_steps": 25000 * iterations,
            "converged": False,
            "skipped": 0,
            "wall_seconds": 10.0 + seed,
            "final_eval_coin_rate": coin,
            "final_eval_delivery_rate": None if method == "ddpg" else delivery,
            "config": {"method": method, "seed": seed, "reducer": {"name": method}},
        }
        (folder / "summary.json").write_text(json.dumps(summary))


@pytest.fixture
def sweep(tmp_path) -> Path:
    root = tmp_path / "sweep"
    for method, seeds in FINALS.items():
        for seed, final in seeds.items():
            write_run(root / method / f"seed={seed}", method, seed, final)
    method, seed, last = FAILED
    write_run(root / method / f"seed={seed}", method, seed, (0, 0, 0, 1), last, finish=False)
    (root / "multirun.yaml").write_text("hydra: {}\n")
    return root


def table_rows(text: str) -> dict[str, list[str]]:
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and cells[0] in FINALS:
            rows[cells[0]] = cells
    return rows


# --------------------------------------------------------------------------- metric functions


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 7, 8, 13, 20, 101])
def test_trim_mean_and_iqm_equal_scipy(n):
    x = np.random.default_rng(n).normal(size=n) * 50 - 100
    assert report.iqm(x) == pytest.approx(stats.trim_mean(x, 0.25))
    assert report.trim_mean(x, 0.1) == pytest.approx(stats.trim_mean(x, 0.1))
    grid = np.random.default_rng(n).normal(size=(n, 3))
    np.testing.assert_allclose(report.trim_mean(grid, 0.25), stats.trim_mean(grid, 0.25))


@pytest.mark.parametrize("n", [4, 8, 20, 40])
def test_iqm_is_mean_of_sorted_middle_half_when_n_divisible_by_4(n):
    x = np.random.default_rng(0).exponential(size=n)
    middle = np.sort(x)[n // 4 : n - n // 4]
    assert report.iqm(x) == pytest.approx(middle.mean())
    # rliable's aggregate_iqm over runs x tasks trims over all scores together
    grid = x.reshape(n // 4, 4)
    assert report.iqm(grid) == pytest.approx(middle.mean())


def test_bootstrap_ci_contains_iqm_shrinks_with_seeds_and_is_reproducible():
    def scores(n):  # the same distribution, quantiles so the test is deterministic
        return stats.norm.ppf((np.arange(n) + 0.5) / n, loc=-100, scale=30)

    small, large = scores(8), scores(80)
    lo_s, hi_s = report.stratified_bootstrap_ci(small)
    lo_l, hi_l = report.stratified_bootstrap_ci(large)
    assert lo_s <= report.iqm(small) <= hi_s
    assert lo_l <= report.iqm(large) <= hi_l
    assert hi_l - lo_l < 0.6 * (hi_s - lo_s)
    assert report.stratified_bootstrap_ci(small) == (lo_s, hi_s)
    assert report.stratified_bootstrap_ci(small, seed=1) != (lo_s, hi_s)
    assert report.stratified_bootstrap_ci([5.0, 5.0, 5.0]) == (5.0, 5.0)


def test_bootstrap_resamples_runs_within_each_task():
    runs = 6
    grid = np.stack([np.arange(runs), 100 + np.arange(runs)], axis=1).astype(float)
    seen = []

    def statistic(sample):
        assert sample.shape == grid.shape
        seen.append(sample)
        return sample.mean()

    report.stratified_bootstrap_ci(grid, statistic, reps=300)
    samples = np.stack(seen)
    assert (samples[:, :, 0] < runs).all() and (samples[:, :, 1] >= 100).all()
    # columns are drawn independently: the two tasks' resampled rows differ
    assert (samples[:, :, 0] != samples[:, :, 1] - 100).any()
    # percentile CI: the 2.5th and 97.5th percentiles of the replicate statistics
    lo, hi = report.stratified_bootstrap_ci(grid, np.mean, reps=300)
    means = samples.mean(axis=(1, 2))
    assert (lo, hi) == pytest.approx(tuple(np.percentile(means, [2.5, 97.5])))


def test_aggregate_curves_aligns_by_iteration_and_skips_nan():
    nan = np.nan
    curves = [
        ([1, 2, 3, 4], [nan, -10.0, nan, -4.0]),
        ([1, 2, 3, 4], [nan, -20.0, nan, -2.0]),
        ([1, 2, 3], [nan, -30.0, -7.0]),  # stopped early, evaluated at 3
    ]
    c = report.aggregate_curves(curves)
    np.testing.assert_array_equal(c.x, [2, 3, 4])
    np.testing.assert_allclose(c.mean, [np.mean([-10, -20, -30]), -7.0, np.mean([-4, -2])])
    np.testing.assert_allclose(c.std, [np.std([-10, -20, -30]), 0.0, np.std([-4, -2])])
    np.testing.assert_array_equal(c.n, [3, 1, 2])
    assert c.runs == 3
    assert report.aggregate_curves([]).x.size == 0


def test_method_order_and_colours_are_fixed():
    names = ["zeta", "rwpca", "ddpg", "kpca", "none", "pca", "cmi", "pre_pca"]
    assert report.sort_methods(names) == [
        "none",
        "pre_pca",
        "cmi",
        "pca",
        "rwpca",
        "ddpg",
        "kpca",
        "zeta",
    ]
    colours = report.method_colors(names)
    assert colours == report.method_colors(list(reversed(names)))
    assert report.method_colors(["rwpca"])["rwpca"] == colours["rwpca"]
    assert len(set(colours.values())) == len(names)


def test_read_metrics_empty_cells_are_nan_and_cut_rows_dropped(sweep):
    m = report.read_metrics(sweep / "pca" / "seed=3" / "metrics.csv")
    assert m["iteration"].tolist() == [1, 2, 3, 4]
    assert np.isnan(m["eval_return"][[0, 1, 3]]).all() and m["eval_return"][2] == mid_eval(0)
    ddpg = report.read_metrics(sweep / "ddpg" / "seed=0" / "metrics.csv")
    assert np.isnan(ddpg["eta"]).all() and np.isnan(ddpg["kl"]).all()


def test_discover_runs_tolerates_layouts(tmp_path):
    root = tmp_path / "mixed"
    write_run(root / "method=rwpca" / "seed=1", "rwpca", 1, FINALS["rwpca"][1])
    write_run(root / "method=pca,seed=2", "pca", 2, FINALS["pca"][2])
    write_run(root / "runs" / "2026-12-12_pixelworld", "cmi", 0, FINALS["cmi"][0])
    write_run(root / "odd" / "seed=5", "pca", 4, FINALS["pca"][0])  # folder and config disagree
    runs = {(r.method, r.seed): r for r in report.discover_runs(root)}
    assert set(runs) == {("rwpca", 1), ("pca", 2), ("cmi", 0), ("odd", 5)}
    assert all(r.finished for r in runs.values())
    assert any("config says pca" in n for n in runs[("odd", 5)].notes)
    assert any("config says 4" in n for n in runs[("odd", 5)].notes)
    assert not runs[("rwpca", 1)].notes


# --------------------------------------------------------------------------- the report


def test_report_end_to_end(sweep, tmp_path, capsys):
    out = tmp_path / "out"
    argv = [str(sweep), "--out", str(out), "--expected-seeds", "4", "--title", "pixelworld"]
    assert report.main([*argv, "--methods", "none,pca,rwpca,cmi,ddpg"]) == 0
    printed = capsys.readouterr().out.split()
    names = ["fig_return.png", "fig_return.pdf", "table.md", "final_scores.csv"]
    assert printed == [str(out / n) for n in names]
    png, pdf = (out / n for n in names[:2])
    assert png.read_bytes().startswith(b"\x89PNG\r\n\x1a\n") and png.stat().st_size > 10_000
    assert pdf.read_bytes().startswith(b"%PDF") and pdf.stat().st_size > 5_000

    text = (out / "table.md").read_text()
    rows = table_rows(text)
    assert list(rows) == ["cmi", "pca", "rwpca", "ddpg"]  # Fig. 4 order; "none" has no row data
    assert "| none | 0/4 |" in text
    for method, seeds in FINALS.items():
        ret, delivery, coin, dims = (
            np.array(v, dtype=float) for v in zip(*seeds.values(), strict=True)
        )
        cells = rows[method]
        assert cells[1] == f"{len(seeds)}/4"
        assert cells[2] == f"{np.mean(ret):.1f} ± {np.std(ret):.1f}"
        assert cells[3].startswith(f"{stats.trim_mean(ret, 0.25):.1f} [")
        if method == "ddpg":  # null in summary.json: taken from the last evaluated row
            assert cells[4] == "0.000 ± 0.000"
        else:
            assert cells[4] == f"{np.mean(delivery):.3f} ± {np.std(delivery):.3f}"
        assert cells[5] == f"{np.mean(coin):.3f} ± {np.std(coin):.3f}"
        assert cells[6] == f"{np.mean(dims):.1f} ± {np.std(dims):.1f}"

        runs = [r for r in report.discover_runs(sweep) if r.method == method]
        s = report.method_stats(method, runs, 4)
        assert s.finished == len(seeds)
        assert s.final_return[:2] == pytest.approx((np.mean(ret), np.std(ret)))
        assert s.dims[:2] == pytest.approx((np.mean(dims), np.std(dims)))
        assert s.iqm == pytest.approx(stats.trim_mean(ret, 0.25))
        assert s.ci[0] <= s.iqm <= s.ci[1]
        curve = report.aggregate_curves(
            [(r.column("iteration"), r.column("eval_return")) for r in runs if r.finished]
        )
        np.testing.assert_array_equal(curve.x, EVALUATED)
        assert curve.mean == pytest.approx([np.mean(mid_eval(ret)), np.mean(ret)])

    issues = text.split("Failed, incomplete and missing runs:")[1]
    method, seed, last = FAILED
    failed = f"- {method} seed {seed}: failed or incomplete (no summary.json), last iteration"
    assert f"{failed} {last}: `{method}/seed={seed}`" in issues  # path relative to the sweep
    assert f"- {MISSING[0]} seed {MISSING[1]}: missing (no run folder)" in issues
    assert all(f"- none seed {k}: missing" in issues for k in range(4))
    assert "- ddpg seed 2: missing" in issues and "- rwpca seed" not in issues

    with open(out / "final_scores.csv", newline="") as f:
        got = list(csv.DictReader(f))
    assert list(got[0]) == list(report.FINAL_SCORE_COLUMNS)
    want = [(m, s, v) for m in ["cmi", "pca", "rwpca", "ddpg"] for s, v in FINALS[m].items()]
    assert [(r["method"], int(r["seed"])) for r in got] == [(m, s) for m, s, _ in want]
    for row, (_, seed, (ret, delivery, coin, dims)) in zip(got, want, strict=True):
        assert float(row["final_eval_return"]) == ret
        assert float(row["final_eval_delivery_rate"]) == delivery
        assert float(row["final_eval_coin_rate"]) == coin
        assert int(row["dims"]) == dims and int(row["iterations"]) == ITERATIONS
        assert int(row["env_steps"]) == 25000 * ITERATIONS
        assert float(row["wall_seconds"]) == 10.0 + seed


def test_all_runs_finished_lists_none_and_defaults_out_to_sweep(tmp_path, capsys):
    root = tmp_path / "clean"
    for seed, final in FINALS["rwpca"].items():
        write_run(root / "rwpca" / f"seed={seed}", "rwpca", seed, final)
    assert report.main([str(root), "--bootstrap-reps", "200"]) == 0
    text = (root / "table.md").read_text()
    assert text.rstrip().endswith("none") and "(200 resamples, seed 0)" in text
    assert "| rwpca | 4 |" in text
    assert (root / "fig_return.png").stat().st_size > 0


def test_errors_are_one_line_with_exit_status_2(tmp_path, capsys):
    assert report.main([str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "does not exist" in err
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    assert report.main([str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no runs" in err


def test_cli_subprocess(sweep, tmp_path):
    out = tmp_path / "cli"
    cmd = [sys.executable, "-m", "rwdr.report", str(sweep), "--out", str(out)]
    result = subprocess.run([*cmd, "--include-incomplete"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert str(out / "table.md") in result.stdout
    assert (out / "fig_return.pdf").stat().st_size > 0  # partial curves plotted too
    rows = table_rows((out / "table.md").read_text())
    assert rows["rwpca"][1] == "4" and rows["pca"][1] == "3"  # the table counts finished runs


def test_report_stands_apart_from_torch_and_the_trainer(sweep, tmp_path):
    """Loaded from its file alone (not through rwdr/__init__), it runs without torch."""
    path = REPORT_PY
    code = (
        "import importlib.util, sys\n"
        f"spec = importlib.util.spec_from_file_location('report', {str(path)!r})\n"
        "m = sys.modules['report'] = importlib.util.module_from_spec(spec)\n"
        "spec.loader.exec_module(m)\n"
        f"assert m.main([{str(sweep)!r}, '--out', {str(tmp_path / 'alone')!r}]) == 0\n"
        "bad = [k for k in sys.modules if k.split('.')[0] in ('torch', 'torchrl', 'rwdr')]\n"
        "assert not bad, bad\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr

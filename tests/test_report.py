"""rwdr.report on synthetic sweep folders with planted numbers; metrics against scipy/rliable.

The package is loaded from its folder, not through ``rwdr/__init__`` (which imports torch): it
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

REPORT_DIR = Path(__file__).resolve().parents[1] / "rwdr" / "report"
_spec = importlib.util.spec_from_file_location(
    "rwdr_report_standalone",
    REPORT_DIR / "__init__.py",
    submodule_search_locations=[str(REPORT_DIR)],
)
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


@pytest.mark.slow  # python -m rwdr.report; main() in-process is tested above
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
    path, folder = REPORT_DIR / "__init__.py", str(REPORT_DIR)
    code = (
        "import importlib.util, sys\n"
        f"spec = importlib.util.spec_from_file_location('report', {str(path)!r}, "
        f"submodule_search_locations=[{folder!r}])\n"
        "m = sys.modules['report'] = importlib.util.module_from_spec(spec)\n"
        "spec.loader.exec_module(m)\n"
        f"assert m.main([{str(sweep)!r}, '--out', {str(tmp_path / 'alone')!r}]) == 0\n"
        "bad = [k for k in sys.modules if k.split('.')[0] in ('torch', 'torchrl', 'rwdr')]\n"
        "assert not bad, bad\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


# --------------------------------------------------------------------------- tetherball (Fig. 5)

TB_COLUMNS = (
    "iteration,env_steps,episodes,train_return,eval_return,dims,eta,kl,seconds,"
    "train_return_rate,train_hit_rate,train_unstable_rate,eval_return_rate,eval_hit_rate,"
    "eval_unstable_rate,sample_kl,ess,skipped,eval_return_std"
).split(",")  # the header rwdr.train writes for task=tetherball
TB_RATES = ["return_rate", "hit_rate", "unstable_rate"]
TB_ITERATIONS = 4
TB_EVALUATED = (2, 4)
# Planted finals per method and seed: (return, return rate, hit rate, unstable rate, dims).
TB_FINALS = {
    "none": {0: (0.2, 0.30, 0.60, 0.0, 20), 1: (0.4, 0.50, 0.70, 0.0, 20)},
    "pca": {
        0: (1.0, 0.60, 0.90, 0.0, 6),
        1: (0.8, 0.55, 0.80, 0.0, 5),
        2: (1.3, 0.75, 0.95, 0.0, 7),
    },
    "rwpca": {
        0: (1.5, 0.80, 1.00, 0.0, 4),
        1: (1.2, 0.70, 0.90, 0.1, 3),  # an unstable turn in the final evaluation
        2: (1.6, 0.90, 1.00, 0.0, 4),
        3: (0.9, 0.40, 0.85, 0.0, 5),
    },
}
TB_TRAIN_UNSTABLE = ("pca", 2, 3, 0.25)  # method, seed, iteration, train_unstable_rate


def write_tetherball_run(folder: Path, method: str, seed: int, final):
    ret, returned, hit, unstable, dims = final
    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "config.yaml").write_text(
        f"task:\n  name: tetherball\nreducer:\n  name: {method}\nseed: {seed}\nmethod: {method}\n"
    )
    with open(folder / "metrics.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(TB_COLUMNS)
        for it in range(1, TB_ITERATIONS + 1):
            row = dict.fromkeys(TB_COLUMNS, "")
            row.update(iteration=it, env_steps=50 * it, episodes=50 * it, dims=dims)
            row.update(train_return=ret - 0.1, eta=0.2, kl=1.0, seconds=1.0, skipped=0)
            row.update(train_return_rate=returned / 2, train_hit_rate=hit / 2)
            train_unstable = 0.0
            if (method, seed, it) == TB_TRAIN_UNSTABLE[:3]:
                train_unstable = TB_TRAIN_UNSTABLE[3]
            row.update(train_unstable_rate=train_unstable, sample_kl=0.9, ess=20)
            if it in TB_EVALUATED:
                last = it == TB_ITERATIONS
                row.update(eval_return=ret if last else ret - 1.0, eval_return_std=0.5)
                row.update(
                    eval_return_rate=returned if last else returned / 2,
                    eval_hit_rate=hit if last else hit / 2,
                    eval_unstable_rate=unstable if last else 0.0,
                )
            writer.writerow([row[c] for c in TB_COLUMNS])
    summary = {
        "final_eval_return": ret,
        "dims": dims,
        "iterations": TB_ITERATIONS,
        "env_steps": 50 * TB_ITERATIONS,
        "wall_seconds": 5.0,
        "final_eval_return_rate": returned,
        "final_eval_hit_rate": hit,
        "final_eval_unstable_rate": unstable,
        "config": {"method": method, "seed": seed, "reducer": {"name": method}},
    }
    (folder / "summary.json").write_text(json.dumps(summary))


@pytest.fixture
def tetherball(tmp_path) -> Path:
    root = tmp_path / "tetherball"
    for method, seeds in TB_FINALS.items():
        for seed, final in seeds.items():
            write_tetherball_run(root / method / f"seed={seed}", method, seed, final)
    return root


def tb_rows(text: str) -> tuple[list[str], dict[str, list[str]]]:
    """The first table of table.md (the per-method one): its header and rows."""
    all_lines = text.splitlines()
    first = next(i for i, line in enumerate(all_lines) if line.startswith("|"))
    lines = []
    for line in all_lines[first:]:
        if not line.startswith("|"):
            break
        lines.append(line)
    header = [c.strip() for c in lines[0].strip().strip("|").split("|")]
    rows = {}
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        rows[cells[0]] = cells
    return header, rows


def test_rates_are_detected_in_a_stable_order(tetherball, sweep):
    assert report.detect_rates(report.discover_runs(tetherball)) == TB_RATES
    assert report.detect_rates(report.discover_runs(sweep)) == ["delivery_rate", "coin_rate"]
    assert report.sort_rates(["zz_rate", "hit_rate", "aa_rate", "coin_rate"]) == [
        "coin_rate",
        "hit_rate",
        "aa_rate",
        "zz_rate",
    ]
    assert report.primary_rate(["coin_rate", "delivery_rate"]) == "delivery_rate"
    assert report.primary_rate(TB_RATES) == "return_rate"
    assert report.primary_rate(["hit_rate", "aa_rate"]) == "hit_rate"
    assert report.primary_rate([]) is None
    for name in ("return", "return_rate", "eval_return_rate", "final_eval_return_rate"):
        assert report.normalise_rate(name) == "return_rate"


def test_tetherball_report_table_figure_and_scores(tetherball, tmp_path):
    out = tmp_path / "tb"
    argv = [str(tetherball), "--out", str(out), "--expected-seeds", "4", "--title", "Fig. 5"]
    assert report.main(argv) == 0
    text = (out / "table.md").read_text()
    header, rows = tb_rows(text)
    assert header == [
        "method",
        "finished runs",
        "final return",
        "IQM final return [95% CI]",
        "final return rate",
        "final hit rate",
        "final unstable rate",
        "final dims",
        "IQM final return rate [95% CI]",
    ]
    assert list(rows) == ["none", "pca", "rwpca"]
    for method, seeds in TB_FINALS.items():
        ret, returned, hit, unstable, dims = (
            np.array(v, dtype=float) for v in zip(*seeds.values(), strict=True)
        )
        cells = rows[method]
        assert cells[1] == f"{len(seeds)}/4"
        assert cells[2] == f"{np.mean(ret):.1f} ± {np.std(ret):.1f}"
        assert cells[3].startswith(f"{stats.trim_mean(ret, 0.25):.1f} [")
        assert cells[4] == f"{np.mean(returned):.3f} ± {np.std(returned):.3f}"
        assert cells[5] == f"{np.mean(hit):.3f} ± {np.std(hit):.3f}"
        assert cells[6] == f"{np.mean(unstable):.3f} ± {np.std(unstable):.3f}"
        assert cells[7] == f"{np.mean(dims):.1f} ± {np.std(dims):.1f}"
        assert cells[8].startswith(f"{stats.trim_mean(returned, 0.25):.3f} [")
        runs = [r for r in report.discover_runs(tetherball) if r.method == method]
        s = report.method_stats(method, runs, 4)
        assert s.success == "return_rate" and list(s.rates) == TB_RATES
        assert s.success_iqm == pytest.approx(stats.trim_mean(returned, 0.25))
        assert s.success_ci[0] <= s.success_iqm <= s.success_ci[1]
        assert s.rates["hit_rate"][:2] == pytest.approx((np.mean(hit), np.std(hit)))
    # hand-computed: rwpca's final return rates 0.8, 0.7, 0.9, 0.4 -> mean 0.7, IQM 0.75
    assert rows["rwpca"][4].startswith("0.700 ± ")
    assert rows["rwpca"][8].startswith("0.750 [")

    # unstable turns are counted under the table, with the largest rate and where it was
    notes = text.split("Failed, incomplete and missing runs:")[0]
    assert (
        "Unstable turns" in notes
        and "2 of 9 runs (finished or not) had any (pca 1, rwpca 1)." in notes
    )
    assert "- max eval_unstable_rate: 0.100 (rwpca seed 1, iteration 4)" in notes
    assert "- max train_unstable_rate: 0.250 (pca seed 2, iteration 3)" in notes
    assert "- unstable turns in pca seed 2: `pca/seed=2`" in notes
    assert "- unstable turns in rwpca seed 1: `rwpca/seed=1`" in notes
    u = report.unstable_turns(report.discover_runs(tetherball))
    assert u.runs == 9 and [(m, s) for m, s, _ in u.affected] == [("pca", 2), ("rwpca", 1)]

    png, pdf = out / "fig_return.png", out / "fig_return.pdf"
    assert png.read_bytes().startswith(b"\x89PNG\r\n\x1a\n") and png.stat().st_size > 10_000
    assert pdf.read_bytes().startswith(b"%PDF")
    groups = {m: [r for r in report.discover_runs(tetherball) if r.method == m] for m in TB_FINALS}
    assert [c for c, _ in report.figure_panels(groups)] == [
        "eval_return",
        "dims",
        "eval_return_rate",
    ]
    curve = report.aggregate_curves(
        [(r.column("iteration"), r.column("eval_return_rate")) for r in groups["rwpca"]]
    )
    np.testing.assert_array_equal(curve.x, TB_EVALUATED)
    assert curve.mean == pytest.approx([0.35, 0.7])

    with open(out / "final_scores.csv", newline="") as f:
        got = list(csv.DictReader(f))
    assert list(got[0]) == list(report.final_score_columns(TB_RATES))
    assert "final_eval_delivery_rate" not in got[0]
    want = [(m, s, v) for m, seeds in TB_FINALS.items() for s, v in seeds.items()]
    assert [(r["method"], int(r["seed"])) for r in got] == [(m, s) for m, s, _ in want]
    for row, (_, _, (ret, returned, hit, unstable, dims)) in zip(got, want, strict=True):
        assert float(row["final_eval_return"]) == ret
        assert float(row["final_eval_return_rate"]) == returned
        assert float(row["final_eval_hit_rate"]) == hit
        assert float(row["final_eval_unstable_rate"]) == unstable
        assert int(row["dims"]) == dims


def test_success_option_picks_the_primary_rate(tetherball, tmp_path, capsys):
    out = tmp_path / "hit"
    assert report.main([str(tetherball), "--out", str(out), "--success", "hit_rate"]) == 0
    header, rows = tb_rows((out / "table.md").read_text())
    assert header[-1] == "IQM final hit rate [95% CI]"
    assert header[4:7] == ["final return rate", "final hit rate", "final unstable rate"]
    for method, seeds in TB_FINALS.items():
        hit = np.array([v[2] for v in seeds.values()])
        assert rows[method][8].startswith(f"{stats.trim_mean(hit, 0.25):.3f} [")
    assert (out / "fig_return.png").stat().st_size > 0
    groups = {"all": report.discover_runs(tetherball)}
    assert report.figure_panels(groups, "hit_rate")[-1] == ("eval_hit_rate", "noise-free hit rate")
    # the same with the metrics column's name
    assert report.main([str(tetherball), "--out", str(out), "--success", "eval_hit_rate"]) == 0
    assert tb_rows((out / "table.md").read_text())[0][-1] == "IQM final hit rate [95% CI]"
    capsys.readouterr()
    assert report.main([str(tetherball), "--out", str(out), "--success", "delivery_rate"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no eval_delivery_rate column" in err
    assert "return_rate, hit_rate, unstable_rate" in err


def test_pixelworld_defaults_to_delivery_rate_and_lists_no_unstable_turns(sweep, tmp_path):
    out = tmp_path / "px"
    assert report.main([str(sweep), "--out", str(out), "--bootstrap-reps", "200"]) == 0
    text = (out / "table.md").read_text()
    header = text.splitlines()[0]
    assert header.endswith("| final dims | IQM final delivery rate [95% CI] |")
    assert "Unstable turns" not in text
    assert report.unstable_turns(report.discover_runs(sweep)) is None
    groups = {"all": report.discover_runs(sweep)}
    assert report.figure_panels(groups)[-1] == ("eval_delivery_rate", "noise-free delivery rate")
    rwpca = np.array([v[1] for v in FINALS["rwpca"].values()])
    assert table_rows(text)["rwpca"][7].startswith(f"{stats.trim_mean(rwpca, 0.25):.3f} [")


def test_variants_share_their_method_colour_and_differ_in_line_style():
    from rwdr.report import METHOD_COLORS, method_colors, method_linestyles

    names = ["pca_plain", "pca_trust_region", "pre_pca", "rwpca", "custom"]
    colors, styles = method_colors(names), method_linestyles(names)
    assert colors["pca_plain"] == colors["pca_trust_region"] == METHOD_COLORS["pca"]
    assert colors["pre_pca"] == METHOD_COLORS["pre_pca"] and colors["custom"] not in (
        METHOD_COLORS.values()
    )
    assert styles["pca_plain"] != styles["pca_trust_region"]
    assert styles["rwpca"] == styles["pre_pca"] == "-"


# --------------------------------------------------------------------- grouping by overrides
def write_overrides(folder: Path, *overrides: str) -> None:
    (folder / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))


def test_runs_are_grouped_by_the_overrides_that_vary(tmp_path):
    """Folders that name no method: an epsilon sweep of one reducer groups by epsilon, a sweep
    over reducer and epsilon by both; the fixed overrides and the seed are left out."""
    root = tmp_path / "sweep"
    for eps in ("0.5", "1.0"):
        for seed in (0, 1):
            folder = root / f"algo.epsilon={eps},task=lqr" / f"seed={seed}"
            write_run(folder, "custom", seed, (-50.0 * float(eps), 1.0, 1.0, 3))
            write_overrides(folder, "task=lqr", f"algo.epsilon={eps}", f"seed={seed}")
    runs = report.discover_runs(root)
    assert sorted({r.method for r in runs}) == ["algo.epsilon=0.5", "algo.epsilon=1.0"]
    assert not any(r.notes for r in runs)

    folder = root / "algo.epsilon=0.5,reducer=pca,task=lqr" / "seed=0"
    write_run(folder, "pca", 0, (-10.0, 1.0, 1.0, 3))
    write_overrides(folder, "task=lqr", "algo.epsilon=0.5", "reducer=pca", "seed=0")
    labels = sorted({r.method for r in report.discover_runs(root)})
    assert labels == [
        "reducer=default,algo.epsilon=0.5",
        "reducer=default,algo.epsilon=1.0",
        "reducer=pca,algo.epsilon=0.5",
    ]


def test_folder_named_methods_keep_their_names_and_custom_is_not_a_method(tmp_path):
    """``<method>/seed=<k>`` folders name the method even when overrides vary beside it; a run
    whose config says method=custom is named by its reducer, so re-laid folders agree."""
    root = tmp_path / "sweep"
    for name, trust in (("pca_plain", "false"), ("pca_trust_region", "true")):
        folder = root / name / "seed=0"
        write_run(folder, "pca", 0, (-10.0, 1.0, 1.0, 3))
        write_overrides(folder, "+method=pca", f"policy.trust_region={trust}", "seed=0")
    relaid = root / "rwpca" / "seed=0"
    write_run(relaid, "custom", 0, (-10.0, 1.0, 1.0, 3))
    summary = json.loads((relaid / "summary.json").read_text())
    summary["config"] = {"method": "custom", "seed": 0, "reducer": {"name": "rwpca"}}
    (relaid / "summary.json").write_text(json.dumps(summary))
    runs = report.discover_runs(root)
    assert sorted(r.method for r in runs) == ["pca_plain", "pca_trust_region", "rwpca"]
    assert not any(r.notes for r in runs), [r.notes for r in runs]


# ------------------------------------------------------------------ probability of improvement
def test_probability_of_improvement_is_the_mann_whitney_statistic():
    x, y = np.array([3.0, 1.0, 2.0, 2.0]), np.array([0.0, 2.0, 5.0])
    u = stats.mannwhitneyu(x, y, alternative="greater").statistic  # ties count one half
    assert report.probability_of_improvement(x, y) == pytest.approx(u / (x.size * y.size))
    assert report.probability_of_improvement(x, x) == 0.5
    assert report.probability_of_improvement([5.0], [1.0, 2.0]) == 1.0
    low, high = report.probability_of_improvement_ci(x, y, reps=500, seed=1)
    assert 0.0 <= low <= report.probability_of_improvement(x, y) <= high <= 1.0
    assert report.probability_of_improvement_ci(x, y, reps=500, seed=1) == (low, high)


def test_table_reports_rwpca_against_every_other_method(sweep):
    report.build_report(sweep, out=sweep / "out", reps=200)
    table = (sweep / "out" / "table.md").read_text()
    rows = {
        line.split("|")[1].strip(): line for line in table.splitlines() if line.startswith("| P(")
    }
    assert set(rows) == {"P(rwpca > pca)", "P(rwpca > cmi)", "P(rwpca > ddpg)"}
    finals = {m: [v[0] for v in FINALS[m].values()] for m in ("rwpca", "pca")}
    expected = report.probability_of_improvement(finals["rwpca"], finals["pca"])
    assert f"| {expected:.2f} [" in rows["P(rwpca > pca)"]


@pytest.mark.slow  # needs rliable (the stats extra, which make test-slow installs)
def test_iqm_bootstrap_and_improvement_agree_with_rliable():
    from rliable import library as rly
    from rliable import metrics as rly_metrics

    rng = np.random.default_rng(3)
    x, y = rng.normal(1.0, 1.0, 12), rng.normal(0.5, 1.5, 9)
    assert report.iqm(x) == pytest.approx(rly_metrics.aggregate_iqm(x[:, None]), rel=1e-12)
    assert report.probability_of_improvement(x, y) == pytest.approx(
        rly_metrics.probability_of_improvement(x[:, None], y[:, None]), rel=1e-12
    )
    reps = 20000  # both CIs are Monte-Carlo estimates: they agree to their sampling error
    _, theirs = rly.get_interval_estimates(
        {"x": x[:, None]}, lambda s: np.array([rly_metrics.aggregate_iqm(s)]), reps=reps
    )
    ours = report.stratified_bootstrap_ci(x, report.iqm, reps=reps)
    np.testing.assert_allclose(ours, theirs["x"][:, 0], atol=0.03 * np.ptp(x))
    _, theirs = rly.get_interval_estimates(
        {"pair": (x[:, None], y[:, None])},
        lambda a, b: np.array([rly_metrics.probability_of_improvement(a, b)]),
        reps=4000,
    )
    ours = report.probability_of_improvement_ci(x, y, reps=4000)
    np.testing.assert_allclose(ours, theirs["pair"][:, 0], atol=0.03)


def test_a_lockstep_job_folder_holds_its_trials_and_lends_them_its_failure(tmp_path):
    """A ``trials=K`` job folder (``.hydra/`` beside ``seed=<k>/`` trials) is not a run
    itself: its trials are, named by the folder above it, and an unfinished trial of a job the
    launcher saw killed reports the job's error.txt."""
    from rwdr.report.analysis import problems

    job = tmp_path / "sweep" / "rwpca" / "seeds=0-1"
    write_run(job / "seed=0", "rwpca", 0, FINALS["rwpca"][0])
    write_run(job / "seed=1", "rwpca", 1, FINALS["rwpca"][1], finish=False)
    (job / ".hydra").mkdir()
    (job / "error.txt").write_text("killed by SIGKILL (signal 9): out of memory?\n")
    runs = report.discover_runs(tmp_path / "sweep")
    assert sorted((r.method, r.seed, r.finished) for r in runs) == [
        ("rwpca", 0, True),
        ("rwpca", 1, False),
    ]
    (found,) = problems(runs, ["rwpca"], None)
    assert found[:2] == ("rwpca", 1) and "failed (killed by SIGKILL" in found[2]

"""End to end: the Hydra entry point, its outputs, its errors, and a learning test on the LQR."""

import json
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from rwdr.builders import EVAL_SEED_OFFSET
from rwdr.envs.lqr import LQRParams, optimal_return
from rwdr.recorder import BASE_COLUMNS
from rwdr.refit import first_episode_mask, returns_to_go, time_features
from rwdr.train import run
from tests.support.cli import (
    ROOT,
    TINY_PIXELWORLD,
    read_metrics,
    rwdr_train,
    rwdr_train_in_process,
)

CONF = str(ROOT / "conf")
REDUCERS = ["none", "pca", "rwpca", "kpca", "pre_pca", "cmi"]


# -- pieces of the hook ------------------------------------------------------------------------
def test_first_episode_mask_and_returns_to_go_by_hand():
    done = torch.tensor([[0, 0, 1, 0, 1], [0, 0, 0, 0, 1]], dtype=torch.bool)
    valid = first_episode_mask(done)
    assert valid.tolist() == [[True, True, True, False, False], [True] * 5]
    reward = torch.tensor([[1.0, 2.0, 3.0, 100.0, 100.0], [1.0, 1.0, 1.0, 1.0, 1.0]])
    assert returns_to_go(reward, valid).tolist() == [
        [6.0, 5.0, 3.0, 0.0, 0.0],
        [5.0, 4.0, 3.0, 2.0, 1.0],
    ]


def test_time_features():
    assert time_features(torch.tensor([[0], [5], [10]]), 10).tolist() == [
        [0.0, 0.0, 0.0],
        [0.5, 0.25, 0.125],
        [1.0, 1.0, 1.0],
    ]


# -- smoke runs of every reducer, and RWR ----------------------------------------------------
# Every reducer under REPS; RWR (the other weights) with the identity and rwPCA, the reducer the
# weights feed: a reducer's code does not depend on which algorithm made its weights.
RWR_REDUCERS = ["none", "rwpca"]
RUNS = [("reps", r) for r in REDUCERS] + [("rwr", r) for r in RWR_REDUCERS]


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """The RUNS; pre_pca in its own sweep, the only one its small pretraining applies to (the
    command line refuses a key the chosen reducer does not use)."""
    folder = tmp_path_factory.mktemp("sweep")
    layout = [f"hydra.sweep.dir={folder}", "hydra.sweep.subdir=${algo.name}-${reducer.name}"]
    others = ",".join(r for r in REDUCERS if r != "pre_pca")
    for algo, reducers in (("reps", others), ("rwr", ",".join(RWR_REDUCERS))):
        code, stderr = rwdr_train_in_process(
            "-m", f"reducer={reducers}", f"algo={algo}", *TINY_PIXELWORLD, *layout
        )
        assert code == 0, stderr[-2000:]
    code, stderr = rwdr_train_in_process(
        "-m",
        "reducer=pre_pca",
        "reducer.pretrain_samples=100",
        "algo=reps",
        *TINY_PIXELWORLD,
        *layout,
    )
    assert code == 0, stderr[-2000:]
    return folder


@pytest.mark.parametrize(("algo", "reducer"), RUNS)
def test_every_reducer_and_algo_writes_its_files(sweep, reducer, algo):
    run_dir = sweep / f"{algo}-{reducer}"
    rows = read_metrics(run_dir)
    assert [int(r["iteration"]) for r in rows] == [1, 2]
    assert list(rows[0])[: len(BASE_COLUMNS)] == list(BASE_COLUMNS)
    for row in rows:
        assert row["eval_return"] != "" and float(row["eval_return"]) <= 2.0
        assert 0 <= float(row["eval_delivery_rate"]) <= float(row["eval_coin_rate"]) <= 1
        assert int(row["dims"]) >= 1 and row["skipped"] == "0"
    assert [int(r["env_steps"]) for r in rows] == [120, 240]
    assert [int(r["episodes"]) for r in rows] == [4, 8]
    summary = json.loads((run_dir / "summary.json").read_text())
    for key in (
        "final_eval_return",
        "best_eval_return",
        "dims",
        "iterations",
        "env_steps",
        "converged",
        "wall_seconds",
        "config",
    ):
        assert key in summary
    assert summary["config"]["reducer"]["name"] == reducer
    assert summary["iterations"] == 2 and summary["env_steps"] == 240
    assert summary["final_eval_return"] == pytest.approx(float(rows[-1]["eval_return"]), rel=1e-5)
    assert list((run_dir / "tensorboard").glob("events.out.tfevents.*"))
    assert not list(run_dir.glob("*.log"))  # Hydra's job log would stay empty: not written


def test_reducers_change_the_dimension_where_they_should(sweep):
    dims = {r: int(read_metrics(sweep / f"reps-{r}")[-1]["dims"]) for r in REDUCERS}
    assert dims["none"] == 441
    assert all(dims[r] < 441 for r in ("pca", "rwpca", "pre_pca", "cmi"))


def test_tensorboard_has_scalars_hparams_and_component_images(sweep):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    folder = sweep / "reps-rwpca" / "tensorboard"
    events = EventAccumulator(str(folder), size_guidance={"images": 0})
    events.Reload()
    scalars = set(events.Tags()["scalars"])
    assert {
        "train/return",
        "train/delivery_rate",
        "eval/return",
        "eval/delivery_rate",
        "reps/eta",
        "reps/ess",
        "controller/kl",
        "controller/tr_step",
        "reducer/dims",
        "time/iteration_seconds",
    } <= scalars
    assert not any(tag.startswith("train/") and tag[6:] in ("eta", "kl", "dims") for tag in scalars)
    assert {"reps/weights", "controller/std"} <= set(events.Tags()["histograms"])
    assert [e.step for e in events.Scalars("train/return")] == [120, 240]
    # components at the start and at both evaluations, as one RGB grid each
    assert [e.step for e in events.Images("reducer/components")] == [0, 120, 240]
    assert [e.step for e in events.Images("eval/episode")] == [240]  # every 2nd evaluation
    assert any("hyperparameters" in tag for tag in events.Tags()["tensors"])

    # the hparams plugin's records come first (a killed run has them), with the run's identity
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    from tensorboard.plugins.hparams import plugin_data_pb2

    (path,) = folder.glob("events.out.tfevents.*")
    tags = [v.tag for e in EventFileLoader(str(path)).Load() for v in e.summary.value]
    assert tags.index("_hparams_/session_start_info") < tags.index("train/return")
    start = next(
        v
        for e in EventFileLoader(str(path)).Load()
        for v in e.summary.value
        if v.tag == "_hparams_/session_start_info"
    )
    data = plugin_data_pb2.HParamsPluginData.FromString(start.metadata.plugin_data.content)
    hparams = {
        k: v.string_value or v.number_value for k, v in data.session_start_info.hparams.items()
    }
    assert hparams["reducer.name"] == "rwpca" and hparams["algo.name"] == "reps"
    assert hparams["task.episodes"] == 4.0  # an overridden key
    experiment = next(
        v
        for e in EventFileLoader(str(path)).Load()
        for v in e.summary.value
        if v.tag == "_hparams_/experiment"
    )
    info = plugin_data_pb2.HParamsPluginData.FromString(experiment.metadata.plugin_data.content)
    metric_tags = {m.name.tag for m in info.experiment.metric_infos}
    flagged = {i.name for i in info.experiment.hparam_infos if i.differs}  # ticked in the UI
    assert flagged == {"algo.name", "method", "reducer.name", "seed", "task.name"}
    assert {"eval/return", "eval/delivery_rate", "eval/coin_rate"} <= metric_tags


def test_gymnasium_task_runs(tmp_path):
    code, stderr = rwdr_train_in_process(
        "task=gym",
        "task.id=Pendulum-v1",
        "task.horizon=20",
        "task.episodes=3",
        "reducer=pca",
        "iterations=2",
        "eval.episodes=3",
        "eval.every=1",
        "log.progress=false",
        f"hydra.run.dir={tmp_path}",
    )
    assert code == 0, stderr[-2000:]
    rows = read_metrics(tmp_path)
    assert len(rows) == 2 and int(rows[-1]["env_steps"]) == 120
    assert "eval_delivery_rate" not in rows[0]


def test_module_colon_id_is_imported_by_gymnasium(tmp_path):
    rwdr_train(
        "task=gym",
        "task.id=envs:rwdr/PixelWorld-v0",
        "task.horizon=10",
        "task.episodes=2",
        "reducer=pca",
        "iterations=1",
        "eval.episodes=2",
        "log.progress=false",
        f"hydra.run.dir={tmp_path}",
    )
    assert len(read_metrics(tmp_path)) == 1


# -- learning ----------------------------------------------------------------------------------
def quiet_config(*overrides: str):
    """The composed config of ``overrides``, without progress bar or TensorBoard."""
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(
            "config", overrides=[*overrides, "log.progress=false", "log.tensorboard=false"]
        )


def lqr_oracle_return(params: LQRParams, episodes: int, seed: int, evaluation: int = 2) -> float:
    """The finite-horizon LQR controller (actions clipped by the env) on the start states of the
    run's ``evaluation``-th evaluation (the 2nd: the first is the start's, row 0)."""
    return optimal_return(params, episodes, seed, evaluation)


def test_reps_with_rwpca_gets_close_to_the_lqr_optimum(tmp_path):
    cfg = quiet_config(
        "task=lqr",
        "reducer=rwpca",
        "iterations=10",
        "eval.every=10",
        "eval.episodes=200",
    )
    summary = run(cfg, tmp_path)
    params = LQRParams.from_mapping(cfg.task)
    oracle = lqr_oracle_return(params, 200, cfg.seed + EVAL_SEED_OFFSET)
    first = float(read_metrics(tmp_path)[0]["train_return"])
    assert first < 5 * oracle  # the initial controller is far from optimal
    assert summary["final_eval_return"] >= 1.15 * oracle, (summary["final_eval_return"], oracle)
    assert summary["dims"] <= params.n_features


def test_trust_region_regulator_with_irrelevant_features_never_collapses(tmp_path):
    """task=lqr_irrelevant: an unrelated random walk is also in the features. As control
    succeeds, the walk's variance outgrows the state's; with the plain refit and the threshold
    rule every drop of n gave a 10-20x worse batch. Trust region + dims_rule=controller: none."""
    cfg = quiet_config(
        "task=lqr_irrelevant",
        "reducer=rwpca",
        "reducer.dims_rule=controller",
        "iterations=60",
        "eval.every=60",
        "eval.episodes=200",
    )
    summary = run(cfg, tmp_path)
    rows = read_metrics(tmp_path)
    returns = [float(r["train_return"]) for r in rows]
    for i in range(10, len(returns)):
        assert returns[i] >= 3.0 * max(returns[:i]), (i + 1, returns[i], max(returns[:i]))
    assert max(float(r["kl"]) for r in rows) <= cfg.policy.kl_bound + 1e-6
    params = LQRParams.from_mapping(cfg.task)
    oracle = lqr_oracle_return(params, 200, cfg.seed + EVAL_SEED_OFFSET)
    assert summary["final_eval_return"] >= 1.4 * oracle, (summary["final_eval_return"], oracle)


def test_start_controller_is_evaluated_at_iteration_zero(tmp_path):
    run(quiet_config("task=lqr", "iterations=2", "eval.every=2"), tmp_path)
    start, *rows = read_metrics(tmp_path, include_start=True)
    assert start["iteration"] == "0" and start["env_steps"] == "0"
    assert start["eval_return"] != "" and start["train_return"] == "" and start["kl"] == ""
    assert [r["iteration"] for r in rows] == ["1", "2"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["start_eval_return"] == pytest.approx(float(start["eval_return"]), rel=1e-5)


@pytest.mark.slow
def test_rwpca_reps_learns_pixelworld(tmp_path):
    """Every one of the 10 sweep seeds reached delivery >= 0.94 in some evaluation by 30."""
    cfg = quiet_config(
        "reducer=rwpca",
        "iterations=30",
        "eval.every=5",
    )
    run(cfg, tmp_path)
    rows = read_metrics(tmp_path)
    evaluated = [r for r in rows if r["eval_return"]]
    assert max(float(r["eval_delivery_rate"]) for r in evaluated) >= 0.9
    assert float(rows[0]["train_return"]) < -500 and float(rows[-1]["train_return"]) > -200


def test_lqr_yaml_carries_every_constant_with_the_env_default():
    """conf/task/lqr.yaml values each constant of LQRParams (the schema is derived from it)."""
    from dataclasses import asdict

    import yaml

    task = yaml.safe_load((ROOT / "conf/task/lqr.yaml").read_text())
    for name, default in asdict(LQRParams()).items():
        assert task[name] == default, name


@pytest.mark.parametrize("trials", [1, 2])
def test_the_iteration_writes_each_row_before_its_checkpoint(trials):
    """A checkpoint must hold the iteration whose metrics.csv row was just written: each trial
    refits, writes its row, then checkpoints (a single run, K = 1, as trials in lockstep)."""
    from tensordict import TensorDict

    from rwdr.builders import Learner
    from rwdr.lockstep import LockstepIteration, ProcessRandom, Trial

    order = []

    class Refit:
        def __init__(self, seed):
            self.seed = seed

        def step(self, trainer, batch):
            order.append(("refit", self.seed))
            return TensorDict(kl=torch.tensor(0.0))

    def trial(seed):
        return Trial(
            seed,
            None,
            Path("."),
            Learner(None, None, None, Refit(seed)),
            ProcessRandom(),
            log=lambda batch: order.append(("row", seed)),
            checkpointer=lambda: order.append(("checkpoint", seed)),
        )

    LockstepIteration([trial(s) for s in range(trials)], None, None).step(
        None, TensorDict({}, batch_size=[2 * trials, 3])
    )
    assert order == [(step, s) for s in range(trials) for step in ("refit", "row", "checkpoint")]


def test_gym_horizon_defaults_to_the_envs_limit_and_says_when_it_truncates(capsys):
    from rwdr.config import ConfigError
    from rwdr.tasks import gym_horizon

    assert gym_horizon("MountainCarContinuous-v0", None, {}) == 999
    assert capsys.readouterr().err == ""
    assert gym_horizon("MountainCarContinuous-v0", 200, {}) == 200
    assert "task.horizon=200 truncates MountainCarContinuous-v0" in capsys.readouterr().err
    assert gym_horizon("Pendulum-v1", 300, {}) == 300  # longer than the limit: no truncation
    assert capsys.readouterr().err == ""
    import gymnasium

    gymnasium.register(
        "rwdr_tests/Unlimited-v0", entry_point="gymnasium.envs.classic_control:PendulumEnv"
    )
    with pytest.raises(ConfigError, match="no max_episode_steps"):
        gym_horizon("rwdr_tests/Unlimited-v0", None, {})


def test_summary_is_strict_json_with_null_for_a_missing_number(tmp_path):
    import math

    from omegaconf import OmegaConf

    from rwdr.recorder import write_summary

    summary = {"final_eval_return": math.nan, "best": torch.tensor(2.5), "dims": 3, "ok": True}
    write_summary(tmp_path / "summary.json", summary, OmegaConf.create({"a": [1.0, math.inf]}))
    text = (tmp_path / "summary.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    data = json.loads(text, parse_constant=lambda name: pytest.fail(f"non-strict {name}"))
    assert data["final_eval_return"] is None and data["best"] == 2.5 and data["dims"] == 3
    assert data["ok"] is True and data["config"] == {"a": [1.0, None]}

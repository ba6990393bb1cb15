"""``python -m rwdr.train task=pixelworld reducer=rwpca algo=reps seed=0``

Algorithm 1 of Parisi et al. (IROS 2017) on a TorchRL Trainer: a Collector samples the
stochastic linear-Gaussian controller on the batched task env, and the refit hook computes
REPS/RWR weights, refits the reducer on the complete features and refits the controller by
weighted maximum likelihood on the reduced ones. Outputs go to the run's Hydra folder.
"""

from __future__ import annotations

import os
import random
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
warnings.filterwarnings("ignore", category=DeprecationWarning, message=r"Creating .*WeightUpdater")

import hydra  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from hydra.types import RunMode  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.trainers import Trainer  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from rwdr.checkpoint import (  # noqa: E402
    Checkpointer,
    CheckpointError,
    check_same_run,
    latest_checkpoint,
    load_checkpoint,
)
from rwdr.config import ConfigError, register_configs, validate  # noqa: E402
from rwdr.contextual import ContextualRefitStepper, EpisodeWindow  # noqa: E402
from rwdr.errors import (  # noqa: E402
    EXIT_CONFIG_ERROR,
    EXIT_RUN_ERROR,
    RunFailed,
    exit_with,
    one_line,
    report_config_errors,
)
from rwdr.evaluate import evaluate  # noqa: E402
from rwdr.hooks import (  # noqa: E402
    IterationLog,
    NonFiniteBatchError,
    RefitStepper,
    first_episode_mask,
)
from rwdr.objectives import make_algorithm  # noqa: E402
from rwdr.policies import LinearGaussianHead, make_policy  # noqa: E402
from rwdr.recorder import TensorBoard, open_run_outputs, write_summary  # noqa: E402
from rwdr.reducers import Identity, Standardized, make_reducer  # noqa: E402
from rwdr.tasks import Task, make_task  # noqa: E402
from rwdr.trust_region import TrustRegion  # noqa: E402

register_configs()

EVAL_SEED_OFFSET = 1_000_003  # evaluation episodes never share a random stream with training
PRETRAIN_SEED_OFFSET = 2_000_003
DEMONSTRATION_SEED_OFFSET = 3_000_003
STANDARDIZE_SEED_OFFSET = 4_000_003


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def make_head(cfg: DictConfig, n_features: int, n_actions: int) -> LinearGaussianHead:
    return LinearGaussianHead(
        n_features,
        n_actions,
        covariance=cfg.policy.covariance,
        init_std=cfg.policy.init_std,
        ridge=cfg.policy.ridge,
        min_std=cfg.policy.min_std,
    )


def make_trust_region(cfg: DictConfig) -> TrustRegion | None:
    """The refit's trust region (``policy.trust_region``), or None for the paper's plain refit."""
    p = cfg.policy
    if not p.trust_region:
        return None
    return TrustRegion(p.kl_bound, p.max_entropy_drop, p.projection_ridge)


def make_collector(env, policy, frames_per_batch: int) -> Collector:
    """The Collector of one batch per iteration; each row starts a fresh episode every batch.

    The refit keeps each row's first episode. ``device=env.device`` puts policy, env and
    storage on one device: left unset, the Collector copies its carrier tensordict to the env's
    device on every step (``.to(cpu)`` of ~20 entries, even on the CPU). ``return_same_td``
    yields the Collector's own buffer instead of a clone of it (one 60 MB copy per pixelworld
    batch): every consumer here (the refit, DDPG's replay buffer) copies the samples it keeps
    before the next batch overwrites the buffer.
    """
    return Collector(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=-1,
        device=env.device,
        reset_at_each_iter=True,
        track_traj_ids=False,
        return_same_td=True,
        auto_register_policy_transforms=False,
    )


def initial_controller_observations(cfg: DictConfig, task: Task, n_samples: int):
    """Observations of the initial controller (zero mean, identity covariance), ``n_samples``
    rows in all, as an iterator of [n_i, m] chunks (one per collected batch: pre-PCA's 500,000
    pixel rows are never held at once)."""
    if task.initial_observations is not None:  # contexts: drawn without simulating
        yield task.initial_observations(n_samples, cfg.seed + PRETRAIN_SEED_OFFSET)
        return
    env = task.make_env(task.episodes, cfg.seed + PRETRAIN_SEED_OFFSET)
    head = make_head(cfg, task.n_features, task.n_actions)
    policy = make_policy(Identity(task.n_features), head, return_log_prob=False)
    collector = make_collector(env, policy, task.episodes * task.horizon)
    bar = tqdm(
        total=n_samples,
        desc="pre_pca samples",
        unit="obs",
        disable=not cfg.log.progress,
        file=sys.stderr,
    )
    remaining = n_samples
    try:
        for batch in collector:
            valid = first_episode_mask(batch.get(("next", "done")).squeeze(-1))
            observations = batch.get("observation")[valid][:remaining]  # a copy
            remaining -= observations.shape[0]
            bar.update(observations.shape[0])
            yield observations
            if remaining <= 0:
                break
    finally:
        bar.close()
        collector.shutdown()


def build_reducer(cfg: DictConfig, task: Task, pretrain: bool = True) -> torch.nn.Module:
    """The configured reducer (each class takes the options of the flat config it knows).

    ``pretrain=False`` skips pre_pca's pretraining (a resumed run loads the fitted state).
    """
    options = OmegaConf.to_container(cfg.reducer)
    name = options.pop("name")
    pretrain_samples = options.pop("pretrain_samples")
    # dims_rule=controller: the kept subspace carries the controller within this KL
    options["controller_kl"] = options.pop("controller_kl_fraction") * cfg.policy.kl_bound
    reducer = make_reducer(name, task.n_features, strict=False, seed=cfg.seed, **options)
    if task.initial_observations is not None and cfg.task.get("standardize", False):
        # contexts: standardised before any reducer, with the start distribution's statistics
        sample = task.initial_observations(
            cfg.task.standardize_samples, cfg.seed + STANDARDIZE_SEED_OFFSET
        )
        reducer = Standardized.from_sample(reducer, sample)
    if name == "pre_pca" and pretrain:
        samples = pretrain_samples or task.episodes * task.horizon
        reducer.pretrain_streamed(initial_controller_observations(cfg, task, samples))
    return reducer


def imitation_start(cfg: DictConfig, task: Task, reducer, head: LinearGaussianHead) -> None:
    """Contextual tasks: pi(theta | s) regressed on demonstrations (paper Sec. IV-B).

    Weighted ML with uniform weights on the reduced contexts gives k, K and the residual Sigma
    (about 0 with 20 demos for 20+ features); Sigma is then widened by ``task.exploration`` times
    the demos' per-parameter standard deviation, squared, so that REPS has something to weigh.
    """
    contexts, actions = task.demonstrations(cfg.seed + DEMONSTRATION_SEED_OFFSET)
    features = reducer(contexts)
    head.fit(features, actions, torch.ones(actions.shape[0], device=actions.device))
    spread = actions.std(0, correction=0) * cfg.task.exploration
    head.set_covariance(head.covariance_matrix + torch.diag(spread**2))


def make_components_drawer(task: Task, reducer, tensorboard: TensorBoard, shown: int):
    if task.image_shape is None or tensorboard is None:
        return None

    def draw(step: int) -> None:
        components = getattr(reducer, "components", None)  # [m, n] for the linear reducers
        pixels = task.image_shape[0] * task.image_shape[1]
        if components is not None and components.ndim == 2 and components.shape[0] == pixels:
            tensorboard.components(components[:, :shown], task.image_shape, step)

    return draw


def resume_point(cfg: DictConfig, run_dir: Path) -> dict | None:
    """The checkpoint to continue from (``resume=true``), checked to belong to this config."""
    path = latest_checkpoint(run_dir) if cfg.resume else None
    if path is None:
        if cfg.resume:
            print(f"rwdr: no checkpoint in {run_dir}: starting from iteration 1", file=sys.stderr)
        return None
    checkpoint = load_checkpoint(path)
    check_same_run(path, checkpoint["config"], cfg)
    print(f"rwdr: resuming {run_dir} after iteration {checkpoint['iteration']}", file=sys.stderr)
    return checkpoint


def run(cfg: DictConfig, run_dir: Path) -> dict:
    validate(cfg)
    start = time.perf_counter()
    torch.set_num_threads(cfg.threads)
    threadpool_limits(cfg.threads)  # numpy's BLAS too (the reducers' Gram matrix runs there)
    seed_everything(cfg.seed)
    device = torch.device(cfg.device)
    task = make_task(cfg.task, device)
    if cfg.baseline.name == "ddpg":
        from rwdr.baselines.ddpg import run_ddpg

        if cfg.resume:  # its replay buffer (up to 1e6 frames) is not checkpointed
            print("rwdr: baseline=ddpg does not resume: starting over", file=sys.stderr)
        return run_ddpg(cfg, task, run_dir)

    checkpoint = resume_point(cfg, run_dir)
    reducer = build_reducer(cfg, task, pretrain=checkpoint is None).to(device)
    head = make_head(cfg, reducer.n_components, task.n_actions).to(device)
    policy = make_policy(reducer, head, return_log_prob=False)  # the refit needs no log-prob
    algorithm = make_algorithm(cfg.algo.name, **algorithm_options(cfg))

    train_env = task.make_env(task.episodes, cfg.seed)
    eval_env = task.make_env(cfg.eval.episodes, cfg.seed + EVAL_SEED_OFFSET)
    frames = task.episodes * task.horizon
    collector = make_collector(train_env, policy, frames)
    if task.keep_episodes is not None:  # contextual episodic: one step per episode
        window = EpisodeWindow(task.keep_episodes)
        stepper = ContextualRefitStepper(
            algorithm,
            reducer,
            head,
            window,
            task.success_keys,
            task.exclude_key,
            trust_region=make_trust_region(cfg),
            min_window=cfg.task.min_window,
        )
    else:
        stepper = RefitStepper(
            algorithm,
            reducer,
            head,
            task.horizon,
            task.success_keys,
            use_time_features=cfg.algo.time_features,
            trust_region=make_trust_region(cfg),
        )
    if task.demonstrations is not None and checkpoint is None:
        imitation_start(cfg, task, reducer, head)
    done = checkpoint["iteration"] if checkpoint is not None else 0
    trainer = Trainer(
        collector=collector,
        total_frames=max(cfg.iterations - done, 0) * frames,
        frame_skip=1,
        optim_steps_per_batch=1,
        loss_module=algorithm,
        optimizer=None,
        optimization_stepper=stepper,
        progress_bar=False,
        logger=None,
    )

    resumed_at = checkpoint["modules"]["log"] if checkpoint else None
    metrics, tensorboard, progress = open_run_outputs(
        run_dir,
        cfg,
        list(task.success_keys),
        f"{task.name} {cfg.reducer.name}/{cfg.algo.name}",
        resumed_at=resumed_at,
    )
    log = IterationLog(
        stepper,
        evaluator=lambda: evaluate(
            eval_env, policy, task.horizon, task.success_keys, task.exclude_key
        ),
        recorder=metrics,
        config=cfg,
        progress=progress,
        tensorboard=tensorboard,
        components=make_components_drawer(task, reducer, tensorboard, cfg.log.components_shown),
    )
    log.register(trainer)
    checkpointer = Checkpointer(
        run_dir,
        cfg,
        modules={"reducer": reducer, "head": head, "stepper": stepper, "log": log},
        envs={"train": train_env, "eval": eval_env},
        log=log,
    )
    checkpointer.register(trainer)
    try:
        if checkpoint is not None:  # after the collector's first reset, which it discards
            unrestored = checkpointer.restore(checkpoint)
            if unrestored:
                print(
                    f"rwdr: the {' and '.join(unrestored)} env of task {task.name} keeps no "
                    "random state: the resumed run is not bit-identical to an uninterrupted one",
                    file=sys.stderr,
                )
        if checkpoint is None and cfg.eval.at_start:
            log.evaluate_start(reducer.n_components)
        if log.iteration < cfg.iterations and not log.converged:
            trainer.train()
    finally:
        progress.close()
        metrics.close()

    history = log.eval_history
    summary = {
        "start_eval_return": log.start_row.get("eval_return"),
        "final_eval_return": history[-1] if history else None,
        "best_eval_return": max(history) if history else None,
        "dims": reducer.n_components,
        "iterations": log.iteration,
        "env_steps": log.env_steps,
        "converged": log.converged,
        "skipped": stepper.skipped_total,
        "wall_seconds": time.perf_counter() - start,
        **{f"final_eval_{k}": log.last_row.get(f"eval_{k}") for k in task.success_keys},
    }
    if tensorboard is not None:
        tensorboard.close({k: v for k, v in summary.items() if isinstance(v, float)})
    write_summary(run_dir / "summary.json", summary, cfg)
    return summary


def algorithm_options(cfg: DictConfig) -> dict:
    a = cfg.algo
    if a.name == "rwr":
        return dict(beta=a.beta)
    return dict(
        epsilon=a.epsilon,
        advantage=a.advantage,
        ridge=a.ridge,
        standardize=a.standardize,
        max_iter=a.max_iter,
        max_restarts=a.max_restarts,
        recondition=a.recondition,
    )


ERROR_FILE = "error.txt"  # a failed run's one-line reason, read by rwdr.report


def fail(run_dir: Path, message: str, code: int) -> None:
    """Stop this job with one line, written to ``error.txt`` too (the run's outputs stay).

    In a multirun the job raises instead of exiting: Hydra marks it failed and the other jobs
    of the sweep finish (a ``sys.exit`` inside a joblib worker would end them all).
    """
    (run_dir / ERROR_FILE).write_text(message + "\n")
    if HydraConfig.get().mode == RunMode.MULTIRUN:
        print(f"rwdr: error: {message}", file=sys.stderr)
        raise RunFailed(message, code)
    exit_with(message, code)


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> float | None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    if cfg.skip_finished and (run_dir / "summary.json").exists():
        print(f"rwdr: {run_dir} is finished (summary.json exists): skipped")
        return None
    (run_dir / ERROR_FILE).unlink(missing_ok=True)
    try:
        summary = run(cfg, run_dir)
    except (ConfigError, CheckpointError) as error:  # one line: Hydra would add a second
        fail(run_dir, one_line(error), EXIT_CONFIG_ERROR)
    except NonFiniteBatchError as error:
        kept = latest_checkpoint(run_dir)
        fail(run_dir, f"{error}; last good checkpoint kept: {kept or 'none yet'}", EXIT_RUN_ERROR)
    print(
        f"rwdr: done in {summary['wall_seconds']:.0f} s, final eval return "
        f"{summary['final_eval_return']}, dims {summary['dims']}\n"
        f"  metrics:     {run_dir / 'metrics.csv'}\n"
        f"  summary:     {run_dir / 'summary.json'}\n"
        f"  tensorboard: tensorboard --logdir {run_dir / 'tensorboard'}"
    )
    return summary["final_eval_return"]


def cli() -> None:
    """``python -m rwdr.train``: config errors become one line on stderr and exit status 2."""
    with report_config_errors():
        main()


if __name__ == "__main__":
    cli()

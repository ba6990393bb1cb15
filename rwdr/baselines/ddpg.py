"""DDPG on the raw features (docs/method.md, "Baselines"): ``python -m rwdr.train baseline=ddpg``.

Lillicrap et al. (ICLR 2016), on TorchRL: ``DDPGLoss`` (target actor and target critic, TD(0)),
``SoftUpdate(tau)``, a ``TensorDictReplayBuffer`` over a ``LazyTensorStorage`` and
``OrnsteinUhlenbeckProcessModule`` exploration, on exactly the environment steps of a REPS run:
each iteration the TorchRL ``Collector`` of :func:`rwdr.builders.make_collector` samples
``task.episodes`` episodes of ``task.horizon`` steps, and each row's first episode (rows restart
after an early delivery, like the REPS refit) goes to the replay buffer. After each batch,
``round(updates_per_step * transitions added)`` gradient steps follow, once the buffer holds
``max(batch_size, warmup_steps)`` transitions. Evaluation and outputs are those of the REPS runs;
``env_steps`` counts every collected frame, as there. The storage holds
``min(buffer_size, iterations * episodes * horizon)`` transitions (a full pixelworld run: 10^6,
allocated lazily). Pixelworld's pixels are integer image codes without pixel noise, so the
storage keeps ``observation`` and ``("next", "observation")`` as int8
(``baseline.compact_observations``, :class:`CompactObservations`): 904 bytes a transition
instead of 3,550 (the writer's int64 ``index`` included), 0.84 GiB instead of 3.3 GiB for 10^6;
sampling casts them back to the very same float32 values. On shared CPUs run it with one torch
thread.

Networks (Lillicrap et al., Sec. 7, low-dimensional case): ``hidden`` = [400, 300], ReLU.

* actor ``mu(s) = center + scale * tanh(.)``, the action box being ``center +- scale``;
* critic ``Q(s, a)``: the state goes through the first layer alone and the action joins at the
  second layer, as in the paper;
* init: hidden layers U[-1/sqrt(f), 1/sqrt(f)] (f = fan-in), final layers U[-3e-3, 3e-3];
* no batch normalisation (the paper used it in the low-dimensional case) and no dropout.

The action space is treated in the box's normalised coordinates ``(a - center) / scale`` in
[-1, 1], which is where Lillicrap et al.'s tasks live: the OU noise is ``ou_sigma * scale`` in
action units (pixelworld's box is +-0.05: the paper's sigma 0.2 in absolute units would be four
times the box's half-width, and clipping would make the exploration bang-bang), and the critic
reads the normalised action. The OU process is TorchRL's (its
default ``dt`` 0.01, as in OpenAI baselines) at full strength throughout: its ``eps`` is only
annealed by ``OrnsteinUhlenbeckProcessModule.step``, which is never called, and its ``sigma``
is not annealed (no ``sigma_min``). ``InitTracker`` resets the noise at each episode start. The
noise is off under DETERMINISTIC exploration, and evaluation calls the actor alone.

Trials in lockstep (rwdr.baselines.ddpg_lockstep, run by the run loop of REPS,
rwdr.train.run_trials; a single run is its K = 1 case): K seeds share one env of K row blocks,
one collector and one evaluation, and each iteration is the Trainer's optimisation step; the K
learners are one
:class:`LockstepDDPG`: TorchRL's ``DDPGLoss``, ``SoftUpdate``, OU module and ``torch.optim.Adam``
over the K trials' networks stacked on a leading dim and vmapped (:class:`Ensemble`), each
trial its own replay buffer and OU generator. Each trial is initialised as the single run of
its seed and takes that run's updates; vmap's batched matmuls round differently at K > 1, so a
trial equals its single run to float32 rounding, not bit for bit (docs/method.md,
"Baselines"); the same seeds twice give the same bits.
"""

from __future__ import annotations

from pathlib import Path

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase

from rwdr.baselines import TRANSITION_KEYS
from rwdr.baselines.ddpg_learner import (
    LOSS_KEYS,
    UPDATE_STATS,
    Ensemble,
    LockstepActor,
    LockstepDDPG,
    TrialNoise,
    continued_generator,
    drawing_from,
    make_lockstep_learner,
)
from rwdr.baselines.ddpg_networks import (
    FINAL_LAYER_INIT,
    ActionBox,
    ActorNet,
    CriticNet,
    fan_in_uniform_,
    make_networks,
)
from rwdr.baselines.ddpg_replay import (
    OBSERVATION_KEYS,
    PIXELWORLD_CODES,
    CompactObservations,
    bytes_per_transition,
    compacts_observations,
    integer_image_codes,
    make_replay_buffer,
)
from rwdr.lockstep import TrialFolder, lockstep_seed, trial_config
from rwdr.recorder import namespaced_scalars
from rwdr.refit import first_episode_mask
from rwdr.tasks import Task
from rwdr.validation import command_line_overrides

# The networks (ddpg_networks), the replay (ddpg_replay) and the learner (ddpg_learner) have
# their own modules; this one is the run and its per-iteration diagnostics, and re-exports
# their names (tests, experiments/ and rwdr.bench import them from here).
__all__ = [
    "DDPG_COLUMNS",
    "FINAL_LAYER_INIT",
    "LOSS_KEYS",
    "OBSERVATION_KEYS",
    "PIXELWORLD_CODES",
    "TRANSITION_KEYS",
    "UPDATE_STATS",
    "ActionBox",
    "ActorNet",
    "CompactObservations",
    "CriticNet",
    "Ensemble",
    "LockstepActor",
    "LockstepDDPG",
    "TrialFolder",
    "TrialNoise",
    "bytes_per_transition",
    "compacts_observations",
    "continued_generator",
    "critic_check",
    "discounted_returns_to_go",
    "drawing_from",
    "fan_in_uniform_",
    "integer_image_codes",
    "lockstep_seed",
    "make_lockstep_learner",
    "make_networks",
    "make_replay_buffer",
    "run_ddpg",
    "run_ddpg_trials",
    "trial_config",
]


# -- diagnostics -------------------------------------------------------------------------------
def discounted_returns_to_go(reward: torch.Tensor, valid: torch.Tensor, gamma: float):
    """[B, T] Monte-Carlo sum_k gamma^k r_{t+k} within each row's first episode."""
    masked = torch.where(valid, reward, torch.zeros_like(reward))
    returns = torch.empty_like(masked)
    running = torch.zeros_like(masked[..., 0])
    for t in reversed(range(masked.shape[-1])):  # zero past the first episode: nothing leaks
        running = masked[..., t] + gamma * running
        returns[..., t] = running
    return returns


def critic_check(q: torch.Tensor, batch: TensorDictBase, gamma: float) -> dict[str, float]:
    """Q [B, T] of the batch's (state, action taken) pairs against their discounted Monte-Carlo
    returns, over the first-episode steps.

    ``q_pred`` / ``discounted_return``: means over all those steps;
    ``q_initial`` / ``discounted_return_initial``: the same at each episode's first step.
    """
    valid = first_episode_mask(batch.get(("next", "done")).squeeze(-1))
    reward = batch.get(("next", "reward")).squeeze(-1)
    returns = discounted_returns_to_go(reward, valid, gamma)
    return {
        "q_pred": q[valid].mean().item(),
        "discounted_return": returns[valid].mean().item(),
        "q_initial": q[:, 0].mean().item(),
        "discounted_return_initial": returns[:, 0].mean().item(),
    }


def _tensorboard_scalars(row: dict, success_names: list[str]) -> dict[str, float]:
    sections = {k: "ddpg" for k in DDPG_COLUMNS if k != "update_seconds"}
    scalars = namespaced_scalars(row, sections)
    scalars["time/update_seconds"] = row["update_seconds"]
    if row["updates"]:
        scalars["time/seconds_per_update"] = row["update_seconds"] / row["updates"]
    return scalars


# Per-iteration DDPG columns, after the common ones in metrics.csv (and in TensorBoard).
DDPG_COLUMNS = (
    "updates",
    "buffer",
    "critic_loss",
    "actor_loss",
    "q_sampled",
    "q_pred",
    "discounted_return",
    "q_initial",
    "discounted_return_initial",
    "update_seconds",
)


# -- the run -----------------------------------------------------------------------------------
def run_ddpg(cfg: DictConfig, task: Task, run_dir: Path) -> dict:
    """One DDPG run: :func:`run_ddpg_trials` of the single trial ``cfg.seed``."""
    return run_ddpg_trials(cfg, task, [(cfg.seed, run_dir)])[0]


def run_ddpg_trials(cfg: DictConfig, task: Task, trials: list[tuple[int, Path]]) -> list[dict]:
    """K DDPG runs in lockstep, one per (seed, run folder) of ``trials``, through the run
    loop (:func:`rwdr.train.run_trials`); their summaries."""
    from rwdr.train import run_trials

    pending = [TrialFolder(seed, trial_config(cfg, seed), folder) for seed, folder in trials]
    for trial in pending:
        trial.folder.mkdir(parents=True, exist_ok=True)
    job = pending[0].folder if len(pending) == 1 else pending[0].folder.parent
    summaries = run_trials(cfg, job, task, pending, command_line_overrides())
    return [summaries[seed] for seed, _ in trials]

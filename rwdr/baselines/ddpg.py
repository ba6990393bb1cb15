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
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import DictConfig
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer, TensorSpec
from torchrl.envs import DTypeCastTransform, InitTracker, TransformedEnv
from torchrl.modules import Actor, OrnsteinUhlenbeckProcessModule, ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from rwdr.builders import EVAL_SEED_OFFSET, make_collector
from rwdr.config import ConfigError, command_line_overrides
from rwdr.evaluate import evaluate, evaluation_columns
from rwdr.recorder import namespaced_scalars, open_run_outputs, write_summary
from rwdr.refit import episode_batch, first_episode_mask
from rwdr.tasks import Task

# Lillicrap et al. (2016), Sec. 7: final layers of actor and critic U[-3e-3, 3e-3], "to ensure the
# initial outputs for the policy and value estimates were near zero". Not in BaselineConf.
FINAL_LAYER_INIT = 3e-3

TRANSITION_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
)
OBSERVATION_KEYS = ("observation", ("next", "observation"))
# Pixelworld's image codes (conf/task/pixelworld.yaml): integers in the int8 range make its
# noise-free observations exactly representable in one byte a pixel.
PIXELWORLD_CODES = ("background_value", "wall_value", "agent_value", "goal_value", "coin_value")


# -- networks ----------------------------------------------------------------------------------
def fan_in_uniform_(layer: nn.Linear, bound: float | None = None) -> nn.Linear:
    """Weights and bias U[-bound, bound]; bound = 1/sqrt(fan-in) unless given."""
    bound = 1 / math.sqrt(layer.in_features) if bound is None else bound
    nn.init.uniform_(layer.weight, -bound, bound)
    nn.init.uniform_(layer.bias, -bound, bound)
    return layer


class ActionBox(nn.Module):
    """The affine map between the action box ``center +- scale`` and [-1, 1]."""

    def __init__(self, spec: Bounded):
        super().__init__()
        low, high = spec.space.low.float(), spec.space.high.float()
        self.register_buffer("center", (high + low) / 2)
        self.register_buffer("scale", (high - low) / 2)

    def to_box(self, unit: torch.Tensor) -> torch.Tensor:
        return self.center + self.scale * unit

    def to_unit(self, action: torch.Tensor) -> torch.Tensor:
        return (action - self.center) / self.scale


class ActorNet(nn.Module):
    """``mu(s)``: Linear-ReLU per hidden width, then Linear and tanh scaled to the action box."""

    def __init__(self, n_features: int, hidden: list[int], spec: Bounded):
        super().__init__()
        widths = [n_features, *hidden]
        layers: list[nn.Module] = []
        for fan_in, width in zip(widths[:-1], widths[1:], strict=True):
            layers += [fan_in_uniform_(nn.Linear(fan_in, width)), nn.ReLU()]
        n_actions = spec.shape[-1]
        layers.append(fan_in_uniform_(nn.Linear(widths[-1], n_actions), FINAL_LAYER_INIT))
        self.body = nn.Sequential(*layers)
        self.box = ActionBox(spec)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.box.to_box(torch.tanh(self.body(observation)))


class CriticNet(nn.Module):
    """``Q(s, a)``: the state alone through the first layer, the (normalised) action joins at the
    second one (Lillicrap et al., Sec. 7), ReLU after each hidden layer, linear output."""

    def __init__(self, n_features: int, hidden: list[int], spec: Bounded):
        super().__init__()
        n_actions = spec.shape[-1]
        self.state_layer = fan_in_uniform_(nn.Linear(n_features, hidden[0]))
        widths = [hidden[0] + n_actions, *hidden[1:]]
        self.layers = nn.ModuleList(
            fan_in_uniform_(nn.Linear(fan_in, width))
            for fan_in, width in zip(widths[:-1], widths[1:], strict=True)
        )
        self.output = fan_in_uniform_(nn.Linear(widths[-1], 1), FINAL_LAYER_INIT)
        self.box = ActionBox(spec)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.state_layer(observation))
        h = torch.cat([h, self.box.to_unit(action)], -1)
        for layer in self.layers:
            h = torch.relu(layer(h))
        return self.output(h)


# -- the learner -------------------------------------------------------------------------------
@dataclass
class DDPGAgent:
    actor: Actor  # observation -> action (the deterministic policy, used for evaluation)
    critic: ValueOperator  # observation, action -> state_action_value
    exploration: TensorDictSequential  # actor + OU noise (the collector's policy)
    noise: OrnsteinUhlenbeckProcessModule
    loss: DDPGLoss
    target_updater: SoftUpdate
    actor_optimizer: torch.optim.Optimizer
    critic_optimizer: torch.optim.Optimizer

    def update(self, batch: TensorDictBase) -> TensorDict:
        """One gradient step of actor and critic on ``batch``, then the soft target update."""
        losses = self.loss(batch)
        self.actor_optimizer.zero_grad(set_to_none=True)
        self.critic_optimizer.zero_grad(set_to_none=True)
        # Both backward before either step: the actor loss graph reads the critic weights.
        (losses["loss_actor"] + losses["loss_value"]).backward()
        self.critic_optimizer.step()
        self.actor_optimizer.step()
        self.target_updater.step()
        return TensorDict(
            critic_loss=losses["loss_value"].detach(),
            actor_loss=losses["loss_actor"].detach(),
            q_sampled=losses["pred_value"].mean(),
        )


def make_agent(
    baseline: DictConfig, n_features: int, action_spec: Bounded, device: torch.device
) -> DDPGAgent:
    """Networks, OU exploration, DDPGLoss, SoftUpdate and the two Adams from ``cfg.baseline``.

    ``action_spec`` is the env's unbatched action spec (a ``Bounded`` box).
    """
    hidden = list(baseline.hidden)
    spec = action_spec.to(device)
    actor = Actor(ActorNet(n_features, hidden, spec), spec=spec).to(device)
    critic = ValueOperator(
        CriticNet(n_features, hidden, spec),
        in_keys=["observation", "action"],
        out_keys=["state_action_value"],
    ).to(device)
    scale = ActionBox(spec).scale.to(device)
    noise = OrnsteinUhlenbeckProcessModule(
        spec, theta=baseline.ou_theta, sigma=baseline.ou_sigma * scale, device=device
    )
    loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=baseline.gamma)
    target_updater = SoftUpdate(loss, tau=baseline.tau)  # before the first loss call
    # The loss's parameters are the modules' own Parameter objects (plus the ActionBox buffers,
    # which must not go to the optimisers): the collector's actor is the one that learns.
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=baseline.actor_lr)
    critic_optimizer = torch.optim.Adam(
        critic.parameters(),
        lr=baseline.critic_lr,
        weight_decay=baseline.critic_weight_decay,  # L2 on the critic only (Lillicrap et al.)
    )
    return DDPGAgent(
        actor=actor,
        critic=critic,
        exploration=TensorDictSequential(actor, noise),
        noise=noise,
        loss=loss,
        target_updater=target_updater,
        actor_optimizer=actor_optimizer,
        critic_optimizer=critic_optimizer,
    )


# -- replay ------------------------------------------------------------------------------------
class CompactObservations(DTypeCastTransform):
    """Replay-buffer transform: ``observation`` and ``("next", "observation")`` are stored as int8
    (``inv``, on ``extend``) and read back as float32 (forward, on ``sample``).

    Every write is checked to round-trip bit for bit (float32 -> int8 -> float32, so NaN, -0.0,
    fractions and values outside [-128, 127] all fail): data that would lose anything raises a
    one-line :class:`~rwdr.config.ConfigError` instead of being stored.
    """

    def __init__(self):
        keys = list(OBSERVATION_KEYS)
        super().__init__(torch.int8, torch.float32, in_keys=keys, in_keys_inv=keys)

    def _inv_apply_transform(self, observation: torch.Tensor) -> torch.Tensor:
        compact = observation.to(self.dtype_in)
        if observation.dtype == self.dtype_out:
            lost = compact.to(self.dtype_out).view(torch.int32) != observation.view(torch.int32)
            if not lost.any():
                return compact
            example = f"{observation[lost][0].item():g}"
        else:
            example = f"dtype {observation.dtype}"
        raise ConfigError(
            "baseline.compact_observations: the observations are not exact int8 codes "
            f"(e.g. {example}); set baseline.compact_observations=false to store them as float32"
        )


def integer_image_codes(task: DictConfig) -> bool:
    """Whether the task declares integer observations: pixelworld without pixel noise, every
    image code an integer (its observations are then those codes and nothing else)."""
    if task.name != "pixelworld" or task.pixel_noise != 0:
        return False
    return all(float(task[key]).is_integer() for key in PIXELWORLD_CODES)


def compacts_observations(
    baseline: DictConfig, task: DictConfig, observation_spec: TensorSpec
) -> bool:
    """``baseline.compact_observations``: ``true`` / ``false`` as set; ``auto`` compacts when the
    task declares integer observations (:func:`integer_image_codes`) and the env's observation
    spec is bounded within the int8 range. Either way each write is checked exactly."""
    setting = str(baseline.compact_observations).lower()
    if setting != "auto":
        return setting == "true"
    if not integer_image_codes(task) or not isinstance(observation_spec, Bounded):
        return False
    int8 = torch.iinfo(torch.int8)
    low, high = observation_spec.space.low, observation_spec.space.high
    return bool(low.min() >= int8.min and high.max() <= int8.max)


def make_replay_buffer(
    baseline: DictConfig, capacity: int, device: torch.device, seed: int, compact: bool = False
) -> TensorDictReplayBuffer:
    """Uniform replay of flat transitions; ``capacity`` = min(buffer_size, transitions a run can
    add), which changes nothing but the memory the storage reserves. ``compact``: store the
    observations as int8 (:class:`CompactObservations`; see :func:`compacts_observations`)."""
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(capacity, device=device),
        batch_size=baseline.batch_size,
        generator=torch.Generator().manual_seed(seed),
        transform=CompactObservations() if compact else None,
    )


def bytes_per_transition(buffer: TensorDictReplayBuffer) -> int:
    """Bytes one stored transition takes, in the dtypes the storage holds (not yet empty)."""
    return buffer.storage[0].bytes()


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


@torch.no_grad()
def critic_check(agent: DDPGAgent, batch: TensorDictBase, gamma: float) -> dict[str, float]:
    """Q of the batch's first-episode steps against their discounted Monte-Carlo returns.

    ``q_pred`` / ``discounted_return``: means over all those steps (state, action taken);
    ``q_initial`` / ``discounted_return_initial``: the same at each episode's first step.
    """
    valid = first_episode_mask(batch.get(("next", "done")).squeeze(-1))
    reward = batch.get(("next", "reward")).squeeze(-1)
    returns = discounted_returns_to_go(reward, valid, gamma)
    q = agent.critic(batch.select("observation", "action")).get("state_action_value").squeeze(-1)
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
    """``cfg.iterations`` iterations of collect -> replay -> updates -> (evaluate); the summary."""
    start = time.perf_counter()
    b = cfg.baseline
    device = torch.device(cfg.device)
    train_env = TransformedEnv(task.make_env(task.episodes, cfg.seed), InitTracker())
    eval_env = task.make_env(cfg.eval.episodes, cfg.seed + EVAL_SEED_OFFSET)
    agent = make_agent(b, task.n_features, train_env.action_spec_unbatched, device)
    frames = task.episodes * task.horizon
    collector = make_collector(train_env, agent.exploration, frames)
    capacity = min(b.buffer_size, cfg.iterations * frames)
    compact = compacts_observations(b, cfg.task, train_env.observation_spec["observation"])
    buffer = make_replay_buffer(b, capacity, device, cfg.seed, compact)
    warmup = max(b.batch_size, b.warmup_steps)
    success_names = list(task.success_keys)

    metrics, tensorboard, progress = open_run_outputs(
        run_dir,
        cfg,
        success_names,
        f"{task.name} ddpg",
        DDPG_COLUMNS,
        overrides=command_line_overrides(),
    )
    env_steps = episodes_seen = updates_total = 0
    update_seconds_total = 0.0
    eval_history: list[float] = []
    row: dict = {}
    clock = time.perf_counter()

    def evaluate_actor() -> dict:
        return evaluation_columns(evaluate(eval_env, agent.actor, task.horizon, task.success_keys))

    start_row = {}
    try:
        if cfg.eval.at_start:  # row 0: the untrained actor, as for the REPS learner
            start_row = {"iteration": 0, "env_steps": 0, "episodes": 0, "dims": task.n_features}
            start_row.update(evaluate_actor())
            start_row["seconds"] = time.perf_counter() - clock
            metrics.write(start_row)
            clock = time.perf_counter()
        for iteration, batch in enumerate(collector, start=1):
            episodes = episode_batch(batch, task.success_keys)
            transitions = episodes.samples.select(*TRANSITION_KEYS)
            buffer.extend(transitions)
            env_steps += batch.numel()
            episodes_seen += episodes.episode_returns.numel()

            n_updates = round(b.updates_per_step * transitions.numel())
            if len(buffer) < warmup:
                n_updates = 0
            tick = time.perf_counter()
            stats = [agent.update(buffer.sample()) for _ in range(n_updates)]
            update_seconds = time.perf_counter() - tick
            updates_total += n_updates
            update_seconds_total += update_seconds

            row = {
                "iteration": iteration,
                "env_steps": env_steps,
                "episodes": episodes_seen,
                "train_return": episodes.episode_returns.mean().item(),
                "dims": task.n_features,
                "eta": None,
                "kl": None,
                "skipped": 0,
                **{f"train_{k}": v for k, v in episodes.successes.items()},
                "updates": n_updates,
                "buffer": len(buffer),
                "update_seconds": update_seconds,
                **critic_check(agent, batch, b.gamma),
            }
            if stats:
                means = torch.stack(stats).mean()
                row.update({k: means[k].item() for k in ("critic_loss", "actor_loss", "q_sampled")})
            final = iteration >= cfg.iterations
            if iteration % cfg.eval.every == 0 or final:
                row.update(evaluate_actor())
                eval_history.append(row["eval_return"])
            row["seconds"] = time.perf_counter() - clock
            clock = time.perf_counter()
            metrics.write(row)
            if tensorboard is not None:
                tensorboard.scalars(_tensorboard_scalars(row, success_names), env_steps)
            progress.update(1)
            progress.set_postfix(ret=f"{row['train_return']:.1f}", q=f"{row['q_initial']:.1f}")
            if final:
                break
    finally:
        collector.shutdown()
        progress.close()
        metrics.close()

    summary = {
        "start_eval_return": start_row.get("eval_return"),
        "final_eval_return": eval_history[-1] if eval_history else None,
        "best_eval_return": max(eval_history) if eval_history else None,
        "dims": task.n_features,
        "iterations": row.get("iteration", 0),
        "env_steps": env_steps,
        "converged": False,
        "skipped": 0,
        "wall_seconds": time.perf_counter() - start,
        **{f"final_eval_{k}": row.get(f"eval_{k}") for k in success_names},
        "updates": updates_total,
        "seconds_per_update": update_seconds_total / updates_total if updates_total else None,
        "buffer_transitions": len(buffer),
        "final_train_return": row.get("train_return"),
        **{
            f"final_{k}": row.get(k)
            for k in ("q_pred", "discounted_return", "q_initial", "discounted_return_initial")
        },
    }
    if tensorboard is not None:
        tensorboard.close()
    write_summary(run_dir / "summary.json", summary, cfg)
    return summary

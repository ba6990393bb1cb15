"""PPO on the raw features (docs/method.md, "Baselines"): ``python -m rwdr.train baseline=ppo``.

Schulman et al., "Proximal Policy Optimization Algorithms" (2017), MuJoCo setting, on TorchRL's
parts, as TorchRL's own sota-implementations/ppo (ppo_mujoco.py, utils_mujoco.py) builds it:

* actor: ``ProbabilisticActor`` of a 64-64 tanh MLP giving the mean, a state-independent
  log-std (``AddStateIndependentNormalScale``) and a ``TanhNormal`` over the env's action box
  (``low``/``high`` of its ``Bounded`` spec, ``tanh_loc=False``): every sampled action lies in
  the box, so the env's own clipping never acts. The noise-free evaluation takes its
  deterministic sample, ``center + half_width * tanh(mean)``;
* critic: ``ValueOperator`` of a 64-64 tanh MLP; orthogonal init (gain 1 actor, 0.01 critic),
  zero biases, as TorchRL's;
* ``GAE(gamma, lambda)`` on the iteration's whole [rows, steps] batch (an episode cut off by the
  batch's end bootstraps from V of its last next-state; a terminated one does not),
  ``ClipPPOLoss`` (clip 0.2, l2 critic loss, advantages normalised per minibatch) and one
  ``torch.optim.Adam`` over both networks (separate networks: the critic coefficient scales
  only the critic's gradient).

Each iteration is one batch of the same Collector (:func:`rwdr.builders.make_collector`) and env
steps as REPS (``task.episodes`` x ``task.horizon`` frames), then ``epochs`` passes over all of
its frames in a fresh random order, in minibatches of ``minibatch_size`` (the last one of a
pass holds the remainder), the advantages recomputed before each pass with the current critic
(as TorchRL's ppo_mujoco.py). The run is REPS's loop (rwdr.train.run_trials, K = 1):
:class:`PPOStepper` is the refit of its iteration, and the iteration log, evaluation,
metrics.csv, checkpoints (actor, critic, Adam and every random state) and summary.json are
rwdr's own (:func:`build_ppo_learner`).
"""

from __future__ import annotations

import torch
from omegaconf import DictConfig
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite
from torchrl.envs.utils import ExplorationType
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.trainers import OptimizationStepper, Trainer

from rwdr.baselines import TRANSITION_KEYS
from rwdr.builders import Learner
from rwdr.refit import check_finite_batch, episode_batch
from rwdr.tasks import Task

# TorchRL's sota-implementations/ppo/utils_mujoco.py: orthogonal init of every Linear layer,
# gain 1 for the actor and 0.01 for the critic, biases zero. Not in BaselineConf.
ACTOR_INIT_GAIN = 1.0
CRITIC_INIT_GAIN = 0.01

# the entries of a collected batch that GAE and the loss read
BATCH_KEYS = TRANSITION_KEYS
# ClipPPOLoss's outputs averaged over an iteration's minibatches, as metrics.csv columns
LOSS_COLUMNS = ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx")
LOSS_COLUMNS += ("clip_fraction",)
# Per-iteration PPO columns, after the common ones in metrics.csv
PPO_COLUMNS = ("updates", *LOSS_COLUMNS, "action_std")


def _mlp(n_in: int, n_out: int, hidden: list[int], gain: float) -> MLP:
    net = MLP(
        in_features=n_in, out_features=n_out, num_cells=list(hidden), activation_class=nn.Tanh
    )
    for layer in net.modules():
        if isinstance(layer, nn.Linear):
            nn.init.orthogonal_(layer.weight, gain)
            layer.bias.data.zero_()
    return net


def make_actor(baseline: DictConfig, n_features: int, action_spec: Bounded) -> ProbabilisticActor:
    """The Gaussian policy squashed into the action box (``action_spec``: the env's unbatched
    ``Bounded`` spec); writes ``loc``, ``scale``, ``action`` and its log-probability."""
    n_actions = action_spec.shape[-1]
    body = nn.Sequential(
        _mlp(n_features, n_actions, baseline.hidden, ACTOR_INIT_GAIN),
        AddStateIndependentNormalScale(n_actions, scale_lb=1e-8),
    )
    return ProbabilisticActor(
        TensorDictModule(body, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=Composite(action=action_spec),
        distribution_class=TanhNormal,
        distribution_kwargs={
            "low": action_spec.space.low,
            "high": action_spec.space.high,
            "tanh_loc": False,
        },
        return_log_prob=True,
        default_interaction_type=ExplorationType.RANDOM,
    )


def make_critic(baseline: DictConfig, n_features: int) -> ValueOperator:
    """V(s) -> ``state_value``."""
    return ValueOperator(_mlp(n_features, 1, baseline.hidden, CRITIC_INIT_GAIN), ["observation"])


def make_loss(baseline: DictConfig, actor, critic) -> tuple[ClipPPOLoss, GAE]:
    """TorchRL's ClipPPOLoss and GAE with ``cfg.baseline``'s values (the entropy term only
    where its coefficient is not 0: Schulman et al.'s MuJoCo setting has none)."""
    loss = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=baseline.clip_epsilon,
        entropy_bonus=baseline.entropy_coef > 0,
        entropy_coeff=baseline.entropy_coef,
        critic_coeff=baseline.critic_coef,
        loss_critic_type="l2",
        normalize_advantage=True,
    )
    advantage = GAE(
        gamma=baseline.gamma, lmbda=baseline.gae_lambda, value_network=critic, time_dim=1
    )
    return loss, advantage


class PPOStepper(OptimizationStepper):
    """One PPO iteration on a collected batch, as the Trainer's optimisation step: ``epochs``
    passes of minibatch Adam steps on ClipPPOLoss, GAE recomputed before each pass. ``last``
    is the iteration's metrics row (the common columns and :data:`PPO_COLUMNS`)."""

    def __init__(self, baseline: DictConfig, task: Task, actor, critic):
        self.actor, self.critic = actor, critic
        self.loss, self.advantage = make_loss(baseline, actor, critic)
        # the loss module's parameters are the actor's and critic's own
        self.optimizer = torch.optim.Adam(
            list(actor.parameters()) + list(critic.parameters()),
            lr=baseline.lr,
            eps=baseline.adam_eps,
        )
        self.epochs = baseline.epochs
        self.minibatch_size = baseline.minibatch_size
        self.task = task
        self.algorithm = self.loss  # what the Trainer holds as its loss module
        self.iterations_done = 0
        self.updates_total = 0
        self.skipped_total = 0  # rwdr.hooks.run_summary: PPO skips no update
        self.last: dict = {}

    def step(self, trainer: Trainer, batch: TensorDictBase) -> TensorDict:
        episodes = episode_batch(batch, self.task.success_keys, self.task.refit_episodes)
        self.iterations_done += 1
        check_finite_batch(batch.reshape(-1), self.iterations_done)
        stats = self.update(batch)
        self.last = {
            "train_return": episodes.episode_returns.mean().item(),
            "n_episodes": episodes.episode_returns.numel(),
            "dims": self.task.n_features,
            **{f"train_{k}": v for k, v in episodes.successes.items()},
            **stats,
        }
        return TensorDict({k: torch.tensor(float(v)) for k, v in stats.items()})

    def advantages(self, data: TensorDictBase) -> TensorDictBase:
        """GAE with the current critic on [rows, steps] ``data``: advantage, value_target."""
        with torch.no_grad():
            return self.advantage(data)

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """The iteration's minibatch updates on ``batch`` [rows, steps] (a collector batch,
        copied here); the means of the loss outputs over its minibatches."""
        keys = (*BATCH_KEYS, self.loss.tensor_keys.sample_log_prob)
        data = batch.select(*keys).clone()
        sums: dict[str, float] = {}
        updates = 0
        for _ in range(self.epochs):
            flat = self.advantages(data).reshape(-1)
            order = torch.randperm(flat.numel(), device=flat.device)
            for index in order.split(self.minibatch_size):
                losses = self.loss(flat[index])
                total = sum(v for k, v in losses.items() if k.startswith("loss_"))
                self.optimizer.zero_grad(set_to_none=True)
                total.backward()
                self.optimizer.step()
                updates += 1
                for key in LOSS_COLUMNS:
                    if key in losses.keys():
                        sums[key] = sums.get(key, 0.0) + losses[key].detach().item()
        self.updates_total += updates
        stats = {key: value / updates for key, value in sums.items()}
        stats["updates"] = updates
        stats["action_std"] = self.action_std().mean().item()
        return stats

    def action_std(self) -> torch.Tensor:
        """The policy's state-independent std, before the tanh (in the box's half-widths)."""
        scale = self.actor.module[0].module[1]  # AddStateIndependentNormalScale
        with torch.no_grad():
            return scale(torch.zeros_like(scale.state_independent_scale))[1]

    def histograms(self) -> dict[str, torch.Tensor]:
        return {"ppo/std": self.action_std()}

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "iterations_done": self.iterations_done,
            "updates_total": self.updates_total,
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.iterations_done = state["iterations_done"]
        self.updates_total = state["updates_total"]


def make_stepper(cfg: DictConfig, task: Task, action_spec: Bounded) -> PPOStepper:
    """Actor, critic, loss and Adam of ``cfg.baseline``, drawn from the global streams (after
    :func:`rwdr.builders.seed_everything`); ``action_spec``: the env's unbatched action box."""
    device = torch.device(cfg.device)
    spec = action_spec.to(device)
    actor = make_actor(cfg.baseline, task.n_features, spec).to(device)
    critic = make_critic(cfg.baseline, task.n_features).to(device)
    return PPOStepper(cfg.baseline, task, actor, critic)


def build_ppo_learner(cfg: DictConfig, task: Task) -> Learner:
    """PPO as the run loop's learner (rwdr.train.run_trials): the actor samples, the
    :class:`PPOStepper` is the iteration's optimisation step, and the summary adds the Adam
    steps taken and the last batch's return."""
    stepper = make_stepper(cfg, task, task.make_env(1, cfg.seed).action_spec_unbatched)

    def summary(log) -> dict:
        return {
            "updates": stepper.updates_total,
            "final_train_return": log.last_row.get("train_return"),
        }

    return Learner(
        reducer=None,
        head=None,
        policy=stepper.actor,
        stepper=stepper,
        n_features=task.n_features,
        label="ppo",
        columns=PPO_COLUMNS,
        summary=summary,
    )

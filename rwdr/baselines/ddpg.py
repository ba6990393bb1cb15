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

import copy
import math
from contextlib import contextmanager, nullcontext
from pathlib import Path

import torch
from omegaconf import DictConfig
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer, TensorSpec
from torchrl.envs import DTypeCastTransform
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import Actor, OrnsteinUhlenbeckProcessModule, ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from rwdr.baselines import TRANSITION_KEYS
from rwdr.builders import seed_everything
from rwdr.config import ConfigError
from rwdr.lockstep import TrialFolder, lockstep_seed, trial_config  # noqa: F401 (experiments/)
from rwdr.recorder import namespaced_scalars
from rwdr.refit import first_episode_mask
from rwdr.tasks import Task
from rwdr.validation import command_line_overrides

# Lillicrap et al. (2016), Sec. 7: final layers of actor and critic U[-3e-3, 3e-3], "to ensure the
# initial outputs for the policy and value estimates were near zero". Not in BaselineConf.
FINAL_LAYER_INIT = 3e-3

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


# -- the networks of one trial -------------------------------------------------------------------
def make_networks(
    baseline: DictConfig, n_features: int, action_spec: Bounded, device: torch.device
) -> tuple[ActorNet, CriticNet]:
    """A trial's actor and critic from ``cfg.baseline``, drawn from the global generator in
    that order. ``action_spec`` is the env's unbatched action spec (a ``Bounded`` box)."""
    hidden = list(baseline.hidden)
    spec = action_spec.to(device)
    return (
        ActorNet(n_features, hidden, spec).to(device),
        CriticNet(n_features, hidden, spec).to(device),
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
    """Whether the task declares integer observations: pixelworld without pixel noise or
    distractor features, every image code an integer (its observations are then those codes
    and nothing else)."""
    if task.name != "pixelworld" or task.pixel_noise != 0 or task.distractors.dims != 0:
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


# -- the learner: K trials' DDPG from TorchRL's parts, vmapped over stacked parameters -----------
class Ensemble(nn.Module):
    """K networks of one architecture as one module on [K, B, ...] inputs, slice k network k's:
    their parameters and buffers stacked on a leading K dim (``TensorDict.from_modules``), the
    forward the networks' own, vmapped over K with the slices put in a parameter-less copy
    (``params.to_module`` inside ``torch.vmap``: tensordict's model ensembling)."""

    def __init__(self, nets: list[nn.Module]):
        super().__init__()
        self.params = TensorDict.from_modules(*nets, as_module=True)
        # not a submodule: its meta tensors are placeholders, never parameters
        self.__dict__["base"] = copy.deepcopy(nets[0]).to("meta")

    def _one(self, params: TensorDictBase, *inputs: torch.Tensor) -> torch.Tensor:
        with params.to_module(self.base):
            return self.base(*inputs)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return torch.vmap(self._one)(self.params, *inputs)


class LockstepActor(TensorDictModuleBase):
    """The K actors of an :class:`Ensemble` on a tensordict of K equal row blocks, block k
    trial k's: ``observation`` [K * B, ..., n] -> ``action`` [K * B, ..., a]."""

    def __init__(self, actors: Ensemble, trials: int):
        super().__init__()
        self.actors = actors
        self.trials = trials
        self.in_keys = ["observation"]
        self.out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get("observation")
        action = self.actors(observation.reshape(self.trials, -1, observation.shape[-1]))
        return tensordict.set("action", action.reshape(*observation.shape[:-1], -1))


@contextmanager
def drawing_from(generator: torch.Generator):
    """The default generator of ``generator``'s device runs ``generator``'s stream inside the
    block (and ``generator`` continues from where the block left it): TorchRL's OU module
    draws its increments from the default generator."""
    device = generator.device
    if device.type == "cpu":
        get, put = torch.get_rng_state, torch.set_rng_state
    else:

        def get():
            return torch.cuda.get_rng_state(device)

        def put(state):
            torch.cuda.set_rng_state(state, device)

    saved = get()
    put(generator.get_state())
    try:
        yield
    finally:
        generator.set_state(get())
        put(saved)


class TrialNoise(TensorDictModuleBase):
    """TorchRL's OU exploration module ``noise`` on K equal row blocks, block k drawing from
    ``generators[k]`` where trial k alone draws from the default generator: one call of the
    module per block, so a trial's noise is its single run's and no other trial's seed
    changes it."""

    def __init__(self, noise: OrnsteinUhlenbeckProcessModule, generators: list[torch.Generator]):
        super().__init__()
        self.noise = noise
        self.generators = generators
        self.in_keys = list(noise.in_keys)
        self.out_keys = list(noise.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return tensordict  # the module is a no-op then
        blocks = tensordict.split(tensordict.shape[0] // len(self.generators))
        noisy = []
        for block, generator in zip(blocks, self.generators, strict=True):
            with drawing_from(generator):
                noisy.append(self.noise(block))
        return tensordict.update(torch.cat(noisy))


def continued_generator(seed: int, device: torch.device) -> torch.Generator:
    """The generator a single run of ``seed`` draws its OU noise from, at this point: on the
    CPU a copy of the global generator (seeded with ``seed``, then drawn by the network init);
    on a GPU the device's generator as ``torch.manual_seed(seed)`` left it (the init ran on
    the CPU)."""
    if device.type == "cpu":
        generator = torch.Generator()
        generator.set_state(torch.get_rng_state())
        return generator
    return torch.Generator(device).manual_seed(seed)


# The minibatch entries the loss reads
LOSS_KEYS = TRANSITION_KEYS
# Columns of LockstepDDPG.update's [K, 3] statistics
UPDATE_STATS = ("critic_loss", "actor_loss", "q_sampled")


class LockstepDDPG:
    """K DDPG learners (a single run: K = 1) made of TorchRL's parts on stacked parameters.

    The K actors and critics are each one :class:`Ensemble` (parameters [K, ...]) inside
    TorchRL's ``Actor`` and ``ValueOperator``; one ``DDPGLoss`` (TD(0), target actor and
    critic, ``reduction="none"``) computes every trial's losses on its own minibatch of a
    [K, N] batch, ``SoftUpdate(tau)`` moves the stacked targets, and one ``torch.optim.Adam``
    per network steps the stacked leaves: Adam, weight decay and the soft update are
    elementwise, so slice k follows trial k's own updates. The summed per-trial mean losses
    give each slice its trial's gradient. A trial that sits an update out (fewer updates this
    iteration) has its parameters, targets and Adam moments put back after the step; the Adam
    step count is one per stacked tensor, so its bias correction counts that update
    (docs/method.md, "Baselines").
    """

    def __init__(
        self,
        baseline: DictConfig,
        nets: list[tuple[ActorNet, CriticNet]],
        generators: list[torch.Generator],
        action_spec: Bounded,
        device: torch.device,
    ):
        self.trials = len(nets)
        spec = action_spec.to(device)
        self.actor = Actor(Ensemble([actor for actor, _ in nets]), spec=spec)
        self.critic = ValueOperator(
            Ensemble([critic for _, critic in nets]),
            in_keys=["observation", "action"],
            out_keys=["state_action_value"],
        )
        self.loss = DDPGLoss(
            self.actor, self.critic, delay_actor=True, delay_value=True, reduction="none"
        )
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=baseline.gamma)
        self.target_updater = SoftUpdate(self.loss, tau=baseline.tau)  # before the first loss
        # The loss trains the ensembles' own stacked Parameters (the ActionBox buffers are not
        # optimised): the collector's actor is the one that learns. fused: one kernel for the
        # whole update (None: torch's default per-tensor loop on the CPU).
        fused = True if baseline.fused_adam else None
        self.actor_optimizer = torch.optim.Adam(
            self.actor.parameters(), lr=baseline.actor_lr, fused=fused
        )
        self.critic_optimizer = torch.optim.Adam(
            self.critic.parameters(),
            lr=baseline.critic_lr,
            weight_decay=baseline.critic_weight_decay,  # L2 on the critic only (Lillicrap et al.)
            fused=fused,
        )
        scale = ActionBox(spec).scale.to(device)
        self.noise = OrnsteinUhlenbeckProcessModule(
            spec, theta=baseline.ou_theta, sigma=baseline.ou_sigma * scale, device=device
        )
        self.policy = LockstepActor(self.actor.module, self.trials)
        self.exploration = TensorDictSequential(self.policy, TrialNoise(self.noise, generators))

    def q(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q [K * B, ...] of K row blocks of observations and actions, block k trial k's."""
        blocks = (self.trials, -1)
        q = self.critic.module(
            observation.reshape(*blocks, observation.shape[-1]),
            action.reshape(*blocks, action.shape[-1]),
        )
        return q.reshape(observation.shape[:-1])

    def _trial_state(self) -> list[torch.Tensor]:
        """Every stacked tensor an update changes: online and target parameters (with the
        ActionBox buffers, which it leaves alone) and the Adam moments."""
        loss = self.loss
        tensors = [
            t
            for params in (
                loss.actor_network_params,
                loss.value_network_params,
                loss.target_actor_network_params,
                loss.target_value_network_params,
            )
            for t in params.values(True, True)
        ]
        for optimizer in (self.actor_optimizer, self.critic_optimizer):
            for state in optimizer.state.values():
                tensors += [state["exp_avg"], state["exp_avg_sq"]]
        return tensors

    @contextmanager
    def sitting_out(self, idle: torch.Tensor):
        """Trials ``idle`` (bool [K]) end the block as they began it; a moment that the block
        creates starts at 0 for them, as it would at their own first update."""
        before = self._trial_state()
        saved = [t.detach()[idle].clone() for t in before]
        yield
        known = {id(t) for t in before}
        with torch.no_grad():
            for t, slices in zip(before, saved, strict=True):
                t[idle] = slices
            for t in self._trial_state():
                if id(t) not in known:
                    t[idle] = 0

    def update(self, batch: TensorDictBase, active: list[bool]) -> torch.Tensor:
        """One gradient step of the ``active`` trials on their minibatches ``batch`` [K, N]
        (an inactive trial's rows are computed and dropped), then their soft target updates.

        Returns [K, 3]: each trial's critic loss, actor loss and mean Q of the minibatch
        (:data:`UPDATE_STATS`), the values ``DDPGLoss`` gives that trial alone.
        """
        losses = self.loss(batch)
        critic_loss = losses["loss_value"].mean(-1)
        actor_loss = losses["loss_actor"].mean(-1)
        on = torch.tensor(active, device=critic_loss.device)
        self.actor_optimizer.zero_grad(set_to_none=True)
        self.critic_optimizer.zero_grad(set_to_none=True)
        # Both backward before either step: the actor loss graph reads the critic weights.
        torch.where(on, actor_loss + critic_loss, 0).sum().backward()
        with self.sitting_out(~on) if not all(active) else nullcontext():
            self.critic_optimizer.step()
            self.actor_optimizer.step()
            self.target_updater.step()
        q = losses["pred_value"].detach().mean(-1)
        return torch.stack([critic_loss.detach(), actor_loss.detach(), q], -1)

    def train(self, buffers: list[TensorDictReplayBuffer], counts: list[int]) -> list[dict]:
        """``counts[k]`` updates of trial k, each on a minibatch of its own buffer, in lockstep:
        a trial with fewer updates sits the last steps out. Each trial's mean critic loss,
        actor loss and Q over its updates ({} for none)."""
        stats = []
        for step in range(max(counts, default=0)):
            active = [step < n for n in counts]
            samples = [
                buffer.sample().select(*LOSS_KEYS) if on else None
                for buffer, on in zip(buffers, active, strict=True)
            ]
            # an inactive trial computes on another's minibatch, and its results are dropped
            filler = next(sample for sample in samples if sample is not None)
            batch = torch.stack([filler if sample is None else sample for sample in samples])
            stats.append(self.update(batch, active))
        means = []
        for k, n in enumerate(counts):
            if n == 0:
                means.append({})
                continue
            trial = torch.stack(stats[:n])[:, k]
            columns = (trial[:, j].contiguous().mean().item() for j in range(len(UPDATE_STATS)))
            means.append(dict(zip(UPDATE_STATS, columns, strict=True)))
        return means


def make_lockstep_learner(
    baseline: DictConfig, seeds: list[int], n_features: int, action_spec: Bounded, device
) -> LockstepDDPG:
    """The trials' learners as one :class:`LockstepDDPG`, trial k's networks initialised and
    its noise seeded as in the single run of ``seeds[k]``: rwdr.train seeds the global
    generators (``seed_everything``), the task and its envs draw nothing from them (their
    envs carry their own), :func:`make_networks` draws the init, and the OU noise continues
    that stream (:func:`continued_generator`)."""
    nets, generators = [], []
    for seed in seeds:
        seed_everything(seed)
        nets.append(make_networks(baseline, n_features, action_spec, device))
        generators.append(continued_generator(seed, device))
    return LockstepDDPG(baseline, nets, generators, action_spec, device)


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

"""The learner: K trials' DDPG from TorchRL's parts, vmapped over stacked parameters (the
overview is :mod:`rwdr.baselines.ddpg`'s docstring)."""

from __future__ import annotations

import copy
from contextlib import contextmanager, nullcontext

import torch
from omegaconf import DictConfig
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import Actor, OrnsteinUhlenbeckProcessModule, ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from rwdr.baselines import TRANSITION_KEYS
from rwdr.baselines.ddpg_networks import ActionBox, ActorNet, CriticNet, make_networks
from rwdr.builders import seed_everything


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

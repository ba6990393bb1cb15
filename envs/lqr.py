"""A linear-quadratic regulator observed through redundant noisy features (rwdr's test task).

## Description
State x in R^d, dynamics x' = x + dt * clip(u), reward -(|x|^2 + action_cost * |u|^2) with the
clipped action. The controller does not see x: it sees ``[x, M x] + noise`` with a fixed random
mixing matrix M (``redundant_features`` rows), so only a d-dimensional subspace of the features
matters, which is what a goal-driven reducer should find. With ``irrelevant_dim`` > 0 the
features also show an unrelated random walk z (``irrelevant_features`` mixtures ``N z``), which
never enters the dynamics or the reward (``task=lqr_irrelevant``).

## Episode End
Truncated after ``horizon`` steps; never terminated.

:meth:`RedundantLQREnv.optimal_gains` gives the finite-horizon LQR controller (Riccati recursion),
the oracle for the learning test.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from rwdr.envs.specs import dataclass_kwargs, done_spec, seed_blocks
from rwdr.ranges import COUNT, NON_NEGATIVE, POSITIVE, POSITIVE_INTEGER, SEED, Number, ranged

OVERFLOW = "larger overflows the float32 features within an episode"


@dataclass(frozen=True)
class LQRParams:
    state_dim: int = ranged(POSITIVE_INTEGER, 2)
    action_dim: int = ranged(POSITIVE_INTEGER, 2)
    redundant_features: int = ranged(COUNT, 20)
    feature_noise: float = ranged(Number(low=0, high=1e6, why=OVERFLOW), 0.01)
    action_cost: float = ranged(NON_NEGATIVE, 0.1)
    init_range: float = ranged(POSITIVE, 1.0)
    max_action: float = ranged(POSITIVE, 1.0)
    dt: float = ranged(Number(low=0, high=1e6, low_open=True, why=OVERFLOW), 0.1)
    horizon: int = ranged(POSITIVE_INTEGER, 50)
    mixing_seed: int = ranged(SEED, 0)
    # an unrelated process seen in the features too: a random walk z in R^irrelevant_dim
    # (z0 ~ U[-init_range, init_range], z' = z + walk_std * N(0, I)) through irrelevant_features
    # random mixtures; it never enters the dynamics or the reward
    irrelevant_dim: int = ranged(COUNT, 0)
    irrelevant_features: int = ranged(COUNT, 0)
    walk_std: float = ranged(NON_NEGATIVE, 0.1)

    def check_relations(self, prefix: str = "") -> None:
        """ValueError naming the key (after ``prefix``) where two constants contradict."""
        if self.action_dim != self.state_dim:
            raise ValueError(
                f"{prefix}action_dim must be {prefix}state_dim={self.state_dim} (x' = x + dt u),"
                f" got {self.action_dim!r}"
            )
        if not (self.irrelevant_dim > 0 or self.irrelevant_features == 0):
            raise ValueError(
                f"{prefix}irrelevant_features must be 0 with {prefix}irrelevant_dim=0 (no walk "
                f"for them to show), got {self.irrelevant_features!r}"
            )

    @classmethod
    def from_mapping(cls, values) -> LQRParams:
        return cls(**dataclass_kwargs(cls, values))

    @property
    def n_features(self) -> int:
        return self.state_dim + self.redundant_features + self.irrelevant_features


class RedundantLQREnv(EnvBase):
    """Batched LQR with redundant observations; keys ``observation``, ``state``, ``step_count``."""

    def __init__(
        self,
        batch_size: int = 25,
        params: LQRParams | None = None,
        device="cpu",
        seed: int | None = None,
    ):
        super().__init__(device=device, batch_size=torch.Size([batch_size]))
        p = self.params = params or LQRParams()
        if p.action_dim != p.state_dim:
            raise ValueError("RedundantLQREnv needs action_dim == state_dim (x' = x + dt u)")
        mixing = torch.Generator().manual_seed(p.mixing_seed)
        self.mixing = torch.randn(p.redundant_features, p.state_dim, generator=mixing).to(
            self.device
        )
        if p.irrelevant_features and not p.irrelevant_dim:
            raise ValueError("irrelevant_features needs irrelevant_dim > 0 (the walk they show)")
        self.irrelevant_mixing = torch.randn(
            p.irrelevant_features, p.irrelevant_dim, generator=mixing
        ).to(self.device)
        bs = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*bs, p.n_features), device=self.device),
            state=Unbounded(shape=(*bs, p.state_dim), device=self.device),
            step_count=Unbounded(shape=(*bs, 1), dtype=torch.int64, device=self.device),
            shape=bs,
            device=self.device,
        )
        self.action_spec = Bounded(
            -p.max_action, p.max_action, shape=(*bs, p.action_dim), device=self.device
        )
        self.reward_spec = Unbounded(shape=(*bs, 1), device=self.device)
        self.done_spec = done_spec(bs, self.device)
        self._set_seed(seed)
        self._x = torch.zeros(*bs, p.state_dim, device=self.device)
        self._z = torch.zeros(*bs, p.irrelevant_dim, device=self.device)
        self._t = torch.zeros(*bs, 1, dtype=torch.long, device=self.device)

    def _set_seed(self, seed):
        """One generator; a sequence of K seeds gives K blocks of rows, block k drawn as a
        ``RedundantLQREnv(B // K, seed=seed[k])`` (``rwdr.envs.specs.seed_blocks``)."""
        self.rngs = []
        for block_seed, _ in seed_blocks(seed, self.batch_size[0]):
            rng = torch.Generator()
            rng.manual_seed(block_seed if block_seed is not None else int(torch.seed() % 2**62))
            self.rngs.append(rng)

    def _block_rngs(self, block: int | None) -> list[torch.Generator]:
        return self.rngs if block is None else [self.rngs[block]]

    def _draw(self, sampler, shape: torch.Size) -> torch.Tensor:
        """``sampler(shape)`` (torch.rand or torch.randn), each block of rows from its own
        generator; one generator draws the whole batch at once."""
        if len(self.rngs) == 1:
            return sampler(shape, generator=self.rngs[0])
        block = (shape[0] // len(self.rngs), *shape[1:])
        return torch.cat([sampler(block, generator=rng) for rng in self.rngs])

    def rng_state(self, block: int | None = None) -> list[torch.Tensor]:
        """The env's generator states (``block``: one seed block's): what a checkpoint keeps."""
        return [rng.get_state() for rng in self._block_rngs(block)]

    def set_rng_state(self, states: list[torch.Tensor], block: int | None = None) -> None:
        rngs = self._block_rngs(block)
        if len(states) != len(rngs):
            raise ValueError(f"rng state has {len(states)} generators, this env {len(rngs)}")
        for rng, state in zip(rngs, states, strict=True):
            rng.set_state(state)

    def _observe(self, x):
        p = self.params
        clean = torch.cat([x, x @ self.mixing.T, self._z @ self.irrelevant_mixing.T], -1)
        noise = self._draw(torch.randn, clean.shape).to(self.device)
        return clean + p.feature_noise * noise

    def _output(self, reward=None):
        bs, p = self.batch_size, self.params
        truncated = self._t >= p.horizon
        out = TensorDict(
            observation=self._observe(self._x),
            state=self._x.clone(),
            step_count=self._t.clone(),
            done=truncated.clone(),
            terminated=torch.zeros_like(truncated),
            truncated=truncated,
            batch_size=bs,
            device=self.device,
        )
        if reward is not None:
            out["reward"] = reward
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs):
        p = self.params
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(-1, 1).to(self.device)
        else:
            mask = torch.ones(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        fresh = (self._draw(torch.rand, self._x.shape) * 2 - 1) * p.init_range
        self._x = torch.where(mask, fresh.to(self.device), self._x)
        if p.irrelevant_dim:
            walk = (self._draw(torch.rand, self._z.shape) * 2 - 1) * p.init_range
            self._z = torch.where(mask, walk.to(self.device), self._z)
        self._t = torch.where(mask, 0, self._t)
        return self._output()

    def _step(self, tensordict: TensorDictBase):
        p = self.params
        action = tensordict.get("action")
        if action.shape != self._x.shape or torch.isnan(action).any():
            raise ValueError(f"lqr action must be a finite tensor of shape {tuple(self._x.shape)}")
        u = action.clamp(-p.max_action, p.max_action)
        cost = self._x.pow(2).sum(-1, keepdim=True) + p.action_cost * u.pow(2).sum(-1, keepdim=True)
        self._x = self._x + p.dt * u
        if p.irrelevant_dim:
            steps = self._draw(torch.randn, self._z.shape).to(self.device)
            self._z = self._z + p.walk_std * steps
        self._t = self._t + 1
        return self._output(reward=-cost)

    def optimal_gains(self) -> list[torch.Tensor]:
        """Finite-horizon LQR gains L_t (u_t = -L_t x_t, unclipped), by the Riccati recursion."""
        p = self.params
        eye = torch.eye(p.state_dim, dtype=torch.float64)
        a, b, q, r = eye, p.dt * eye, eye, p.action_cost * eye
        value = torch.zeros_like(eye)
        gains = []
        for _ in range(p.horizon):
            gain = torch.linalg.solve(r + b.T @ value @ b, b.T @ value @ a)
            value = q + a.T @ value @ (a - b @ gain)
            gains.append(gain)
        return gains[::-1]


def optimal_return(params: LQRParams, episodes: int, seed: int, evaluation: int = 1) -> float:
    """Mean return of the finite-horizon LQR controller (``optimal_gains``; the env clips its
    actions) on the start states of the ``evaluation``-th reset of a ``RedundantLQREnv`` of
    ``episodes`` rows seeded ``seed``: each earlier pass draws what an earlier evaluation drew
    from the env's stream (a run's evaluation env: row 0's start evaluation is the 1st)."""
    env = RedundantLQREnv(episodes, params, seed=seed)
    gains = env.optimal_gains()
    for _ in range(evaluation):
        td, total = env.reset(), torch.zeros(episodes)
        for gain in gains:
            td["action"] = -(td["state"].double() @ gain.T).float()
            td = env.step(td)
            total += td["next", "reward"].squeeze(-1)
            td = td["next"]
    return total.mean().item()

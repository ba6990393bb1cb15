"""Pixelworld as a batched TorchRL env: B rows of :class:`PixelWorldDynamics` at once, one
random stream per row (:func:`row_seeds`)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from rwdr.envs.pixelworld.dynamics import (
    PixelWorldDynamics,
    PixelWorldParams,
    PixelWorldState,
    _stream,
    row_seeds,
)
from rwdr.envs.specs import done_spec, flag_spec, seed_blocks


class PixelWorldEnv(EnvBase):
    """Batched pixelworld as a TorchRL env (``batch_size=[B]``).

    Keys: ``observation`` [B, 441], ``state`` [B, 4] (x, y, hole centre, has_coin), ``step_count``
    [B, 1], and per step ``coin_collected``, ``delivered``, ``bumped`` [B, 1] (bool).

    Example:
        >>> env = PixelWorldEnv(batch_size=4, seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "observation"].shape
        torch.Size([4, 3, 441])
    """

    def __init__(
        self,
        batch_size: int = 25,
        params: PixelWorldParams | None = None,
        device: torch.device | str = "cpu",
        seed: int | None = None,
    ):
        super().__init__(device=device, batch_size=torch.Size([batch_size]))
        self.dynamics = PixelWorldDynamics(params, device=self.device)
        p = self.dynamics.params
        bs = self.batch_size
        low, high = self.dynamics.observation_bounds()
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*bs, p.n_features), device=self.device)
            if math.isinf(high)
            else Bounded(low, high, shape=(*bs, p.n_features), device=self.device),
            state=Unbounded(shape=(*bs, 4), device=self.device),
            step_count=Unbounded(shape=(*bs, 1), dtype=torch.int64, device=self.device),
            coin_collected=flag_spec(bs, self.device),
            delivered=flag_spec(bs, self.device),
            bumped=flag_spec(bs, self.device),
            shape=bs,
            device=self.device,
        )
        self.action_spec = Bounded(-p.max_speed, p.max_speed, shape=(*bs, 2), device=self.device)
        self.reward_spec = Unbounded(shape=(*bs, 1), device=self.device)
        self.done_spec = done_spec(bs, self.device)
        self._set_seed(seed)
        self._state = self._placeholder_state()

    def _placeholder_state(self) -> PixelWorldState:
        """Zeros until the first reset (drawing here would shift every row's random stream)."""
        b = self.batch_size[0]
        return PixelWorldState(
            agent=torch.zeros(b, 2, device=self.device),
            hole=torch.zeros(b, device=self.device),
            has_coin=torch.zeros(b, dtype=torch.bool, device=self.device),
            step=torch.zeros(b, dtype=torch.long, device=self.device),
        )

    @property
    def params(self) -> PixelWorldParams:
        return self.dynamics.params

    def _set_seed(self, seed: int | Sequence[int] | None):
        """One stream per row; a sequence of K seeds gives K blocks of rows, block k seeded as
        a ``PixelWorldEnv(B // K, seed=seed[k])`` (``rwdr.envs.specs.seed_blocks``)."""
        self._generators, noise = [], []
        blocks = seed_blocks(seed, self.batch_size[0])
        self._blocks = len(blocks)
        for block_seed, rows in blocks:
            streams = [_stream(s) for s in row_seeds(block_seed, rows)]
            if self.params.pixel_noise > 0:
                first = int(torch.randint(0, 2**62, (1,), generator=streams[0]).item())
                noise.append(torch.Generator().manual_seed(first))
            self._generators += streams
        # one block: the generator itself, drawn for all rows at once (as before blocks)
        self._noise = (noise[0] if len(noise) == 1 else noise) if noise else None

    def _all_generators(self) -> list[torch.Generator]:
        noise = self._noise if isinstance(self._noise, list) else [self._noise]
        return [*self._generators, *(noise if self._noise is not None else [])]

    def _block_generators(self, block: int | None) -> list[torch.Generator]:
        """All generators, or those of seed block ``block``: exactly what the env of that
        block's seed alone holds (its rows' streams, then its pixel noise)."""
        if block is None:
            return self._all_generators()
        rows = len(self._generators) // self._blocks
        own = self._generators[block * rows : (block + 1) * rows]
        noise = self._noise if isinstance(self._noise, list) else [self._noise]
        return [*own, *([noise[block]] if self._noise is not None else [])]

    def rng_state(self, block: int | None = None) -> list[torch.Tensor]:
        """Every row's generator state (and the pixel noise's): what a checkpoint keeps;
        ``block``: those of one seed block (a trial in lockstep)."""
        return [generator.get_state() for generator in self._block_generators(block)]

    def set_rng_state(self, states: list[torch.Tensor], block: int | None = None) -> None:
        generators = self._block_generators(block)
        if len(states) != len(generators):
            raise ValueError(f"rng state has {len(states)} generators, this env {len(generators)}")
        for generator, state in zip(generators, states, strict=True):
            generator.set_state(state)

    def _output(self, state, reward=None, terminated=None, truncated=None, events=None):
        b = self.batch_size[0]
        zeros = torch.zeros(b, 1, dtype=torch.bool, device=self.device)
        terminated = zeros if terminated is None else terminated[:, None]
        truncated = zeros.clone() if truncated is None else truncated[:, None]
        events = events or {}
        entries = dict(
            observation=self.dynamics.observe(state, self._noise),
            state=state.as_vector(),
            step_count=state.step[:, None].clone(),
            **{
                name: events[name][:, None] if name in events else zeros.clone()
                for name in ("coin_collected", "delivered", "bumped")
            },
            done=terminated | truncated,
            terminated=terminated,
            truncated=truncated,
        )
        if reward is not None:
            entries["reward"] = reward[:, None]
        # Every entry is made here with the env's batch shape and device, so TensorDict's
        # per-entry validation is skipped (~60 us of a ~450 us step at B = 25; the specs are
        # checked by check_env_specs in the tests).
        return TensorDict._new_unsafe(entries, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        b = self.batch_size[0]
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(b).to(self.device)
        else:
            mask = torch.ones(b, dtype=torch.bool, device=self.device)
        rows = mask.nonzero().flatten().tolist()
        if rows:
            fresh = self.dynamics.sample_initial([self._generators[i] for i in rows])
            full = PixelWorldState(
                self._state.agent.clone(),
                self._state.hole.clone(),
                self._state.has_coin.clone(),
                self._state.step.clone(),
            )
            index = torch.tensor(rows, device=self.device)
            full.agent[index], full.hole[index] = fresh.agent, fresh.hole
            full.has_coin[index], full.step[index] = fresh.has_coin, fresh.step
            self._state = full
        return self._output(self._state)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        result = self.dynamics.step(self._state, tensordict.get("action"))
        new_state = result.state
        stepping = tensordict.get("_step", None)
        if stepping is not None:  # rollout(break_when_all_done=True) freezes finished rows
            new_state = self._state.where(stepping.reshape(-1).to(self.device), new_state)
        self._state = new_state
        events = dict(
            coin_collected=result.coin_collected, delivered=result.delivered, bumped=result.bumped
        )
        return self._output(new_state, result.reward, result.terminated, result.truncated, events)

"""Pixelworld (Parisi et al., IROS 2017, Sec. IV-A, Fig. 3; dynamics of mips ``CollectWall``).

## Description
An agent in the unit square must pick up a coin and deliver it to a goal, crossing a horizontal
wall through a hole that slides along it. The agent only sees a 21x21 single-channel image of the
scene, flattened to 441 features.

There is exactly one implementation of the rules, :class:`PixelWorldDynamics`, working on batched
torch tensors on any device. Two thin views sit on top of it:

* :class:`PixelWorldEnv`, a TorchRL ``EnvBase`` with ``batch_size=[B]`` (partial resets through
  ``_reset``; one ``torch.Generator`` per row, so row ``i`` of the env seeded with ``seed``
  replays the single env reset with ``seed=row_seeds(seed, B)[i]``);
* :class:`PixelWorldGymEnv`, a Gymnasium env, registered as ``rwdr/PixelWorld-v0`` by
  ``import rwdr`` (or ``import rwdr.envs``).

## Action Space
``Box(-max_speed, max_speed, (2,))`` (default 0.05): the displacement of the agent. Actions outside
the box are **clipped** to it (the paper's box; mips projects onto a disk instead). A NaN or
wrongly shaped action raises ``ValueError``.

## Observation Space
The image of :meth:`PixelWorldDynamics.render`, flattened row-major with rows = y cells and columns
= x cells (feature ``iy * 21 + ix``). Cell of a point: ``(floor(x / 0.05), floor(y / 0.05))``
evaluated in exact arithmetic (a 1e-5-cell guard absorbs float32 error, so the goal (0.9, 0.8)
is cell (18, 16)). Codes: background 0; wall row (``floor(wall_y / 0.05)``) -10 except the hole
cells ``ceil((hc - hole_width) / 0.05) .. floor((hc + hole_width) / 0.05)`` (clipped to the grid),
which are 0; goal 10; coin 20 until picked up; the agent a 5-cell plus-shaped cross of -5
(clipped at the border), with the wall drawn over it. Optional i.i.d. Gaussian noise of std
``pixel_noise``.

## Rewards
From the pre-move position: ``-dist(agent, coin)`` before the pickup, ``-dist(agent, goal)`` after.
The step that picks the coin up (the new position within ``reach_radius`` of the coin) earns +1
instead; the step that delivers it (carrying the coin, new position within ``reach_radius`` of the
goal) earns +1 and ends the episode. ``-1`` is added when the move was blocked by the wall or left
the square.

## Dynamics of one step
1. ``a = clip(action, -max_speed, max_speed)``, ``p' = p + a``.
2. Out of bounds: any coordinate of ``p'`` ``<= 0`` or ``>= 1``; ``p'`` is then clipped to [0, 1].
3. Blocked: the move crosses ``y = wall_y`` while ``x`` is outside ``(hc - hole_width/2,
   hc + hole_width/2)``; the agent then stays where it was.
4. The hole moves: ``hc <- (hc + hole_speed) mod 1`` (it wraps around from the right to the left).

## Starting State
Agent uniform in the square minus the band ``|y - wall_y| < start_margin``; hole centre uniform in
[0, 1); no coin. ``reset(options={"agent": (x, y), "hole": hc, "has_coin": b})`` places any of them.

## Episode End
Terminated on delivery; truncated after ``horizon`` steps (default 1000).

## Arguments
Every constant is a field of :class:`PixelWorldParams`, mirrored in ``conf/task/pixelworld.yaml``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from rwdr.envs.specs import dataclass_kwargs, done_spec, flag_spec, seed_blocks
from rwdr.ranges import (
    FINITE,
    NON_NEGATIVE,
    POSITIVE,
    POSITIVE_INTEGER,
    UNIT,
    Items,
    Number,
    ranged,
)

POINT = Items(UNIT, length=2, why="an (x, y) point of the unit square")

# Guard for cell indices (in cells): the image rule's floor/ceil are meant in exact arithmetic, and
# positions are float32.
_INDEX_EPS = 1e-5


@dataclass(frozen=True)
class PixelWorldParams:
    """Every number of the task (docs/method.md "Pixelworld"); defaults: the paper's and mips'."""

    coin: tuple[float, float] = ranged(POINT, (0.2, 0.1))
    goal: tuple[float, float] = ranged(POINT, (0.9, 0.8))
    reach_radius: float = ranged(POSITIVE, 0.1)
    wall_y: float = ranged(Number(low=0, high=1, low_open=True, high_open=True), 0.5)
    hole_width: float = ranged(Number(low=0, high=1, low_open=True), 0.2)
    hole_speed: float = ranged(FINITE, 0.025)
    max_speed: float = ranged(POSITIVE, 0.05)
    start_margin: float = ranged(
        Number(low=0, high=0.5, high_open=True, why="the start band's half-width"), 0.1
    )
    horizon: int = ranged(POSITIVE_INTEGER, 1000)
    cell_size: float = ranged(POSITIVE, 0.05)
    grid_size: int = ranged(POSITIVE_INTEGER, 21)
    pickup_reward: float = ranged(FINITE, 1.0)
    delivery_reward: float = ranged(FINITE, 1.0)
    penalty: float = ranged(FINITE, 1.0)
    background_value: float = ranged(FINITE, 0.0)
    wall_value: float = ranged(FINITE, -10.0)
    agent_value: float = ranged(FINITE, -5.0)
    goal_value: float = ranged(FINITE, 10.0)
    coin_value: float = ranged(FINITE, 20.0)
    pixel_noise: float = ranged(NON_NEGATIVE, 0.0)

    def check_relations(self, prefix: str = "") -> None:
        """ValueError naming the key (after ``prefix``) where two constants contradict."""
        room = min(self.wall_y, 1 - self.wall_y)
        if not self.start_margin <= room:
            raise ValueError(
                f"{prefix}start_margin must be at most {room:.3g}, the wall's distance to the "
                f"nearer edge (the band of no start |y - {prefix}wall_y| < {prefix}start_margin "
                f"must lie in the square), got {self.start_margin!r}"
            )

    @classmethod
    def from_mapping(cls, values) -> PixelWorldParams:
        """Build from a dict-like (e.g. a Hydra node), ignoring keys that are not task constants."""
        kwargs = dataclass_kwargs(cls, values)
        for key in ("coin", "goal"):
            if key in kwargs:
                kwargs[key] = tuple(float(v) for v in kwargs[key])
        return cls(**kwargs)

    @property
    def n_features(self) -> int:
        return self.grid_size * self.grid_size


@dataclass
class PixelWorldState:
    """Batched state: agent [B, 2], hole centre [B], has_coin [B] (bool), step [B] (long)."""

    agent: torch.Tensor
    hole: torch.Tensor
    has_coin: torch.Tensor
    step: torch.Tensor

    def where(self, mask: torch.Tensor, other: PixelWorldState) -> PixelWorldState:
        """Rows where ``mask`` is True from ``other``, the rest from ``self``."""
        return PixelWorldState(
            agent=torch.where(mask[:, None], other.agent, self.agent),
            hole=torch.where(mask, other.hole, self.hole),
            has_coin=torch.where(mask, other.has_coin, self.has_coin),
            step=torch.where(mask, other.step, self.step),
        )

    def as_vector(self) -> torch.Tensor:
        """[B, 4]: x, y, hole centre, has_coin (as float)."""
        return torch.cat(
            [self.agent, self.hole[:, None], self.has_coin[:, None].to(self.agent.dtype)], -1
        )


@dataclass
class StepResult:
    state: PixelWorldState
    reward: torch.Tensor  # [B]
    terminated: torch.Tensor  # [B] bool
    truncated: torch.Tensor  # [B] bool
    coin_collected: torch.Tensor  # [B] bool, this step
    delivered: torch.Tensor  # [B] bool, this step
    bumped: torch.Tensor  # [B] bool, this step (blocked by the wall or out of bounds)


class PixelWorldDynamics:
    """The rules of pixelworld on batched torch tensors. Stateless: states go in and come out."""

    def __init__(self, params: PixelWorldParams | None = None, device: torch.device | str = "cpu"):
        self.params = params or PixelWorldParams()
        self.device = torch.device(device)
        p = self.params
        self._coin = torch.tensor(p.coin, dtype=torch.float32, device=self.device)
        self._goal = torch.tensor(p.goal, dtype=torch.float32, device=self.device)
        cells = torch.arange(p.grid_size, device=self.device)
        self._cells = cells
        self._wall_row = self._cell(p.wall_y)
        background = torch.full((p.grid_size, p.grid_size), p.background_value, device=self.device)
        background[self._cell(p.goal[1]), self._cell(p.goal[0])] = p.goal_value
        self._background = background
        self._coin_cell = (self._cell(p.coin[1]), self._cell(p.coin[0]))
        self._under_coin = float(background[self._coin_cell])  # the code once it is picked up
        # (row, column) offsets of the agent's plus-shaped cross, its centre first
        self._cross = torch.tensor([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], device=self.device)

    def _cell(self, coordinate: float) -> int:
        return min(
            int(math.floor(coordinate / self.params.cell_size + _INDEX_EPS)),
            self.params.grid_size - 1,
        )

    # -- states -----------------------------------------------------------------------------
    def sample_initial(self, generators: list[torch.Generator]) -> PixelWorldState:
        """One initial state per generator; each row draws exactly 3 uniforms from its own."""
        p = self.params
        u = torch.stack([torch.rand(3, generator=g, dtype=torch.float64) for g in generators])
        u = u.to(self.device)
        low_band = p.wall_y - p.start_margin
        allowed = 1.0 - 2 * p.start_margin  # length of [0, low_band) U (high_band, 1]
        y = u[:, 1] * allowed
        y = torch.where(y >= low_band, y + 2 * p.start_margin, y)
        agent = torch.stack([u[:, 0], y], -1).float()
        n = len(generators)
        return PixelWorldState(
            agent=agent,
            hole=u[:, 2].float(),
            has_coin=torch.zeros(n, dtype=torch.bool, device=self.device),
            step=torch.zeros(n, dtype=torch.long, device=self.device),
        )

    def place(
        self, state: PixelWorldState, agent=None, hole=None, has_coin=None
    ) -> PixelWorldState:
        """A copy of ``state`` with the given fields overwritten (broadcast over the batch)."""
        out = PixelWorldState(
            state.agent.clone(), state.hole.clone(), state.has_coin.clone(), state.step.clone()
        )
        if agent is not None:
            agent_t = torch.as_tensor(agent, dtype=torch.float32, device=self.device)
            if agent_t.shape[-1] != 2 or not torch.isfinite(agent_t).all():
                raise ValueError(f"option 'agent' must be a finite (x, y) pair, got {agent!r}")
            if ((agent_t < 0) | (agent_t > 1)).any():
                raise ValueError(f"option 'agent' must lie in [0, 1]^2, got {agent!r}")
            out.agent[:] = agent_t
        if hole is not None:
            hole_f = float(hole)
            if not 0.0 <= hole_f <= 1.0:
                raise ValueError(f"option 'hole' must lie in [0, 1], got {hole!r}")
            out.hole[:] = hole_f
        if has_coin is not None:
            out.has_coin[:] = bool(has_coin)
        return out

    # -- actions ----------------------------------------------------------------------------
    def validate_action(self, action: torch.Tensor, batch: int) -> torch.Tensor:
        if action.shape != (batch, 2):
            raise ValueError(
                f"pixelworld action must have shape ({batch}, 2) here, got {tuple(action.shape)}"
            )
        if torch.isnan(action).any():
            raise ValueError("pixelworld action contains NaN")
        return action.to(device=self.device, dtype=torch.float32)

    # -- one step ---------------------------------------------------------------------------
    def step(self, state: PixelWorldState, action: torch.Tensor) -> StepResult:
        p = self.params
        action = self.validate_action(action, state.agent.shape[0])
        move = action.clamp(-p.max_speed, p.max_speed)
        agent = state.agent
        moved = agent + move
        out_of_bounds = ((moved <= 0) | (moved >= 1)).any(-1)
        y, new_y, x = agent[:, 1], moved[:, 1], agent[:, 0]
        # strictly opposite sides of the wall line: exact, as the product of two nonzero
        # float32 differences of coordinates in [0, 1] cannot underflow to 0 (wall_y > 1e-19)
        crossing = (y - p.wall_y) * (new_y - p.wall_y) < 0
        half = p.hole_width / 2
        in_hole = (x > state.hole - half) & (x < state.hole + half)
        blocked = crossing & ~in_hole
        moved = moved.clamp(0.0, 1.0)
        new_agent = torch.where(blocked[:, None], agent, moved)
        new_hole = torch.remainder(state.hole + p.hole_speed, 1.0)

        target = torch.where(state.has_coin[:, None], self._goal, self._coin)  # the next stop
        distance_penalty = -(agent - target).norm(dim=-1)
        reached = (new_agent - target).norm(dim=-1) < p.reach_radius
        delivered = state.has_coin & reached
        collected = ~state.has_coin & reached
        bonus = torch.where(state.has_coin, p.delivery_reward, p.pickup_reward)
        reward = torch.where(reached, bonus, distance_penalty)
        bumped = out_of_bounds | blocked
        reward = torch.where(bumped, reward - p.penalty, reward)

        step = state.step + 1
        new_state = PixelWorldState(new_agent, new_hole, state.has_coin | collected, step)
        return StepResult(
            state=new_state,
            reward=reward,
            terminated=delivered,
            truncated=(step >= p.horizon) & ~delivered,
            coin_collected=collected,
            delivered=delivered,
            bumped=bumped,
        )

    # -- observation ------------------------------------------------------------------------
    def render(self, state: PixelWorldState, noise: torch.Generator | None = None) -> torch.Tensor:
        """The [B, grid, grid] image of codes (rows = y cells, columns = x cells).

        Drawn in place, back to front (background and goal, coin, agent cross, wall): a few
        [B]- and [B, 5]-sized ops and one scatter, not full-image masks (every step renders B
        images, and at B = 25 the op count, not the pixel count, sets the cost).
        """
        p = self.params
        n, size = state.agent.shape[0], p.grid_size
        image = self._background.expand(n, size, size).clone()
        coin_row, coin_col = self._coin_cell
        image[:, coin_row, coin_col] = torch.where(state.has_coin, self._under_coin, p.coin_value)

        ij = torch.floor(state.agent.double() / p.cell_size + _INDEX_EPS).long().clamp(0, size - 1)
        cross = ij[:, None, :].flip(-1) + self._cross  # [B, 5, (row, column)]
        on_grid = ((cross >= 0) & (cross < size)).all(-1)
        flat = cross[..., 0] * size + cross[..., 1]
        flat = torch.where(on_grid, flat, flat[:, :1])  # arms off the grid: the centre again
        image.view(n, size * size).scatter_(1, flat, p.agent_value)

        hole = state.hole.double()
        hole_lo = torch.ceil((hole - p.hole_width) / p.cell_size - _INDEX_EPS)
        hole_hi = torch.floor((hole + p.hole_width) / p.cell_size + _INDEX_EPS)
        in_hole = (self._cells >= hole_lo[:, None]) & (self._cells <= hole_hi[:, None])
        image[:, self._wall_row, :].masked_fill_(~in_hole, p.wall_value)
        if p.pixel_noise > 0:
            image = image + p.pixel_noise * block_normal(image.shape, noise).to(self.device)
        return image

    def observe(
        self, state: PixelWorldState, noise: torch.Generator | list | None = None
    ) -> torch.Tensor:
        """The flattened [B, grid*grid] observation."""
        return self.render(state, noise).flatten(1)

    def observation_bounds(self) -> tuple[float, float]:
        if self.params.pixel_noise > 0:
            return -math.inf, math.inf
        p = self.params
        codes = (p.background_value, p.wall_value, p.agent_value, p.goal_value, p.coin_value)
        return min(codes), max(codes)


def row_seeds(seed: int | None, n: int) -> list[int]:
    """The episode-stream seed of each of ``n`` rows of a batched env seeded with ``seed``.

    Hashed through ``numpy.random.SeedSequence([seed, row])``, so that envs with nearby seeds
    (runs with seeds 0, 1, 2, ... or a training and an evaluation env) share no row's stream;
    ``seed + row`` would give seeds 0 and 1 all but one row in common. Row ``i`` replays the
    Gymnasium env reset with ``seed=row_seeds(seed, n)[i]``.
    """
    if seed is None:
        seed = int(torch.randint(0, 2**62, (1,)).item())
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return [
        int(
            np.random.SeedSequence([seed, row]).generate_state(2, np.uint32).view(np.uint64)[0] >> 1
        )
        for row in range(n)
    ]


def block_normal(shape: torch.Size, generators) -> torch.Tensor:
    """Standard normals of ``shape`` (CPU): rows split into equal blocks, one per generator (a
    single generator draws them all at once, as before lockstep trials)."""
    if not isinstance(generators, list):
        return torch.randn(shape, generator=generators, device="cpu")
    rows = shape[0] // len(generators)
    block = (rows, *shape[1:])
    return torch.cat([torch.randn(block, generator=g, device="cpu") for g in generators])


def _stream(seed: int) -> torch.Generator:
    """The random stream of one row's (or one Gymnasium env's) episodes."""
    return torch.Generator().manual_seed(int(seed))


# ---------------------------------------------------------------------------------------------
# TorchRL view
# ---------------------------------------------------------------------------------------------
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


# ---------------------------------------------------------------------------------------------
# Gymnasium view
# ---------------------------------------------------------------------------------------------
_RGB = {  # Fig. 3 colours
    "background": (255, 255, 255),
    "wall": (0, 0, 0),
    "agent": (0, 0, 255),
    "goal": (0, 200, 0),
    "coin": (255, 215, 0),
}


def image_to_rgb(codes: np.ndarray, params: PixelWorldParams, scale: int = 16) -> np.ndarray:
    """Colour a [grid, grid] code image (rows = y) with y pointing up, upscaled ``scale`` times."""
    rgb = np.empty((*codes.shape, 3), dtype=np.uint8)
    rgb[:] = _RGB["background"]
    for name in ("wall", "agent", "goal", "coin"):
        rgb[np.isclose(codes, getattr(params, f"{name}_value"))] = _RGB[name]
    rgb = rgb[::-1]  # row 0 (y = 0) at the bottom
    return np.ascontiguousarray(rgb.repeat(scale, 0).repeat(scale, 1))


class PixelWorldGymEnv(gym.Env):
    """One pixelworld as a Gymnasium env; keyword arguments override :class:`PixelWorldParams`.

    Example:
        >>> import gymnasium as gym, envs
        >>> env = gym.make("rwdr/PixelWorld-v0")
        >>> obs, info = env.reset(seed=0, options={"agent": (0.2, 0.2), "hole": 0.5})
        >>> obs.shape, info["state"].tolist()
        ((441,), [0.20000000298023224, 0.20000000298023224, 0.5, 0.0])
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, render_mode: str | None = None, render_scale: int = 16, **params):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.dynamics = PixelWorldDynamics(replace(PixelWorldParams(), **params))
        p = self.dynamics.params
        low, high = self.dynamics.observation_bounds()
        self.observation_space = gym.spaces.Box(low, high, (p.n_features,), np.float32)
        self.action_space = gym.spaces.Box(-p.max_speed, p.max_speed, (2,), np.float32)
        self.render_mode = render_mode
        self.render_scale = render_scale
        self._generator: torch.Generator | None = None
        self._noise: torch.Generator | None = None
        self._state: PixelWorldState | None = None

    @property
    def params(self) -> PixelWorldParams:
        return self.dynamics.params

    def _info(self, state, events=None) -> dict:
        events = events or {}
        return {
            "state": state.as_vector()[0].numpy().astype(np.float64),
            "coin_collected": bool(events.get("coin_collected", torch.zeros(1, dtype=bool))[0]),
            "delivered": bool(events.get("delivered", torch.zeros(1, dtype=bool))[0]),
            "bumped": bool(events.get("bumped", torch.zeros(1, dtype=bool))[0]),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None or self._generator is None:
            start = seed if seed is not None else int(self.np_random.integers(2**62))
            self._generator = _stream(start)
            if self.params.pixel_noise > 0:
                self._noise = torch.Generator().manual_seed(
                    int(torch.randint(0, 2**62, (1,), generator=self._generator).item())
                )
        options = dict(options or {})
        unknown = set(options) - {"agent", "hole", "has_coin"}
        if unknown:
            raise ValueError(
                f"unknown reset option(s) {sorted(unknown)}; allowed: agent, hole, has_coin"
            )
        state = self.dynamics.sample_initial([self._generator])
        self._state = self.dynamics.place(state, **options)
        return self._observe(), self._info(self._state)

    def _observe(self) -> np.ndarray:
        return self.dynamics.observe(self._state, self._noise)[0].numpy()

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        array = np.asarray(action, dtype=np.float32)
        if array.shape != (2,):
            raise ValueError(f"pixelworld action must have shape (2,), got {array.shape}")
        result = self.dynamics.step(self._state, torch.from_numpy(array.copy())[None])
        self._state = result.state
        events = dict(
            coin_collected=result.coin_collected, delivered=result.delivered, bumped=result.bumped
        )
        return (
            self._observe(),
            float(result.reward[0]),
            bool(result.terminated[0]),
            bool(result.truncated[0]),
            self._info(result.state, events),
        )

    def codes(self) -> np.ndarray:
        """The current noise-free [grid, grid] code image (rows = y cells)."""
        return self.dynamics.render(self._state)[0].numpy()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._state is None:
            raise RuntimeError("call reset() before render()")
        return image_to_rgb(self.codes(), self.params, self.render_scale)

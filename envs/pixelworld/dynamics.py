"""Pixelworld (Parisi et al., IROS 2017, Sec. IV-A, Fig. 3; dynamics of mips ``CollectWall``).

## Description
An agent in the unit square must pick up a coin and deliver it to a goal, crossing a horizontal
wall through a hole that slides along it. The agent only sees a 21x21 single-channel image of the
scene, flattened to 441 features.

There is exactly one implementation of the rules, :class:`PixelWorldDynamics`, working on batched
torch tensors on any device. Two thin views sit on top of it:

* :class:`~rwdr.envs.pixelworld.batched.PixelWorldEnv`, a TorchRL ``EnvBase`` with
  ``batch_size=[B]`` (partial resets through ``_reset``; one ``torch.Generator`` per row, so row
  ``i`` of the env seeded with ``seed`` replays the single env reset with
  ``seed=row_seeds(seed, B)[i]``);
* :class:`~rwdr.envs.pixelworld.env.PixelWorldGymEnv`, a Gymnasium env, registered as
  ``rwdr/PixelWorld-v0`` by ``import rwdr`` (or ``import rwdr.envs``).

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
from dataclasses import dataclass

import numpy as np
import torch

from rwdr.envs.specs import dataclass_kwargs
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

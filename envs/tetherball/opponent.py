"""Distractor contexts of tetherball (``task.context_distractors=K``): K
opponent-state variables appended to the 20-variable context that move but never enter the turn.

## Description
Variable ``i`` stands for one part of an opponent's state, cycling through
:data:`OPPONENT_LAYOUT` (an opponent arm's 4 joint angles, its 4 joint velocities and its
paddle's centre; the next 11 variables are a second arm, and so on): ``offset + amplitude * x``,
with ``x`` a smooth random process over the turns of a row (a batch row is one table, its turns
one after another)::

    x(t) = c * sum_h a_h sin(phi_h + omega_h t),   h = 1..HARMONICS,   t = the row's turn count

drawn per row and variable when the env is made: ``a_h ~ N(0, 1)``, ``phi_h ~ U[0, 2 pi)``,
periods ``2 pi / omega_h ~ U[MIN_PERIOD, MAX_PERIOD]`` turns (those of
``rwdr.envs.distractors``' oscillations), ``c = sqrt(2 / sum_h a_h^2)`` so that ``x`` has
variance 1 over the phases, ``|x| <= sqrt(2 HARMONICS)``. The amplitudes are large against the
real context's spread (6 rad/s joint velocities, 0.5 m paddle positions), the paper's "high
variance" irrelevant directions; the trainer's ``task.standardize`` puts every column at unit
variance anyway.

Nothing the simulator reads depends on them: the ball, the robot and the reward of a turn are
those of the env without distractors.

## Seeding
A row block of seed ``s`` (``rwdr.envs.specs.seed_blocks``) draws its phases, periods and
amplitudes from ``numpy.random.default_rng(SeedSequence([s, STREAM_TAG]))``: the env's own seed,
a stream apart from the ball's (``default_rng(s)``), so that the turns are unchanged and the
same seed gives the same distractors. After the draw the process is a function of the turn
count alone: :meth:`OpponentState.state` (what a checkpoint keeps) is the counts.
"""

from __future__ import annotations

import json

import numpy as np

from rwdr.envs.distractors import DistractorParams
from rwdr.envs.specs import seed_blocks

__all__ = ["OPPONENT_LAYOUT", "STREAM_TAG", "OpponentState", "opponent_names"]

STREAM_TAG = 0x0FF0_9E77  # SeedSequence([seed, STREAM_TAG]): the opponent's own stream
HARMONICS = 3
MIN_PERIOD, MAX_PERIOD = DistractorParams.min_period, DistractorParams.max_period  # turns
# (name, offset, amplitude) of one opponent arm, standing at -x (the robot's arm is at +x)
OPPONENT_LAYOUT = (
    *((f"joint_{j}", 0.0, 1.5) for j in ("yaw", "shoulder", "elbow", "wrist")),  # rad
    *((f"joint_vel_{j}", 0.0, 6.0) for j in ("yaw", "shoulder", "elbow", "wrist")),  # rad/s
    *((f"paddle_pos_{a}", o, 0.5) for a, o in zip("xyz", (-1.5, 0.0, 1.2), strict=True)),  # m
)


def opponent_names(k: int) -> tuple[str, ...]:
    """The names of ``k`` distractor variables: ``opponent{arm}_{part}``."""
    n = len(OPPONENT_LAYOUT)
    return tuple(f"opponent{i // n}_{OPPONENT_LAYOUT[i % n][0]}" for i in range(k))


def _layout(k: int) -> tuple[np.ndarray, np.ndarray]:
    n = len(OPPONENT_LAYOUT)
    offset = np.array([OPPONENT_LAYOUT[i % n][1] for i in range(k)])
    amplitude = np.array([OPPONENT_LAYOUT[i % n][2] for i in range(k)])
    return offset, amplitude


def _rng(seed: int | None) -> np.random.Generator:
    if seed is None:
        return np.random.default_rng()
    return np.random.default_rng(np.random.SeedSequence([int(seed), STREAM_TAG]))


class OpponentState:
    """``k`` opponent-state variables for ``rows`` rows; :meth:`values` [rows, k] (float64).

    Example:
        >>> opponent = OpponentState(3, 5, seed=0)
        >>> opponent.values().shape, opponent_names(12)[11]
        ((3, 5), 'opponent1_joint_yaw')
    """

    def __init__(self, rows: int, k: int, seed: int | list[int] | None):
        self.rows, self.k = int(rows), int(k)
        shape = (HARMONICS,)
        draws = []
        for s, n in seed_blocks(seed, self.rows):
            rng = _rng(s)
            a = rng.standard_normal((n, self.k, *shape))
            phase = rng.uniform(0.0, 2 * np.pi, (n, self.k, *shape))
            period = rng.uniform(MIN_PERIOD, MAX_PERIOD, (n, self.k, *shape))
            draws.append((a, phase, 2 * np.pi / period))
        a, self._phase, self._omega = (np.concatenate(d) for d in zip(*draws, strict=True))
        self._weight = a * np.sqrt(2.0 / np.maximum((a**2).sum(-1, keepdims=True), 1e-12))
        self._offset, self._amplitude = _layout(self.k)
        self.turns = np.zeros(self.rows, dtype=np.int64)  # each row's turn count t

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) [k]: ``offset -+ amplitude sqrt(2 HARMONICS)``."""
        reach = self._amplitude * np.sqrt(2.0 * HARMONICS)
        return self._offset - reach, self._offset + reach

    def values(self, rows: np.ndarray | None = None) -> np.ndarray:
        """The variables of ``rows`` (default all) at their current turn: [len(rows), k]."""
        rows = np.arange(self.rows) if rows is None else np.asarray(rows)
        t = self.turns[rows].astype(np.float64)[:, None, None]
        wave = np.sin(self._phase[rows] + self._omega[rows] * t)
        x = (self._weight[rows] * wave).sum(-1)
        return self._offset + self._amplitude * x

    def advance(self, rows: np.ndarray | None = None) -> None:
        """The next turn of ``rows`` (default all)."""
        if rows is None:
            self.turns += 1
        else:
            self.turns[np.asarray(rows)] += 1

    def state(self, block: int | None = None, blocks: int = 1) -> str:
        """The turn counts (as JSON), of one of ``blocks`` equal row blocks where given."""
        return json.dumps(self._block(block, blocks, self.turns).tolist())

    def set_state(self, state: str, block: int | None = None, blocks: int = 1) -> None:
        turns = np.asarray(json.loads(state), dtype=np.int64)
        view = self._block(block, blocks, self.turns)
        if turns.shape != view.shape:
            raise ValueError(f"opponent state has {turns.size} rows, this block {view.size}")
        view[...] = turns

    def _block(self, block: int | None, blocks: int, array: np.ndarray) -> np.ndarray:
        if block is None:
            return array
        n = self.rows // blocks
        return array[block * n : (block + 1) * n]

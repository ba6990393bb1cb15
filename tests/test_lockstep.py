"""Trials in lockstep (docs/method.md, "Trials in lockstep")."""

from __future__ import annotations

import pytest
import torch

from rwdr.envs.lqr import LQRParams, RedundantLQREnv
from rwdr.envs.pixelworld import PixelWorldEnv, PixelWorldParams
from rwdr.envs.specs import seed_blocks

SEEDS = [3, 0, 11]


def _pixelworld(batch, seed, noise=0.0):
    return PixelWorldEnv(batch, PixelWorldParams(horizon=6, pixel_noise=noise), seed=seed)


def _lqr(batch, seed):
    params = LQRParams(horizon=6, irrelevant_dim=2, irrelevant_features=3)
    return RedundantLQREnv(batch, params, seed=seed)


def _tetherball(batch, seed):
    pytest.importorskip("mujoco")
    from rwdr.envs.tetherball.batched import TetherballBatchEnv

    return TetherballBatchEnv(batch, seed=seed)


def _rollout(env, actions: torch.Tensor, steps: int):
    """Reset, then ``steps`` steps of the given [B, steps, a] actions (resetting done rows)."""
    out = [env.reset()]
    td = out[0]
    for t in range(steps):
        td = td.set("action", actions[:, t])
        td, td_next = env.step_and_maybe_reset(td)
        out.append(td.get("next").exclude("observation", inplace=False))
        out.append(td_next.select("observation"))
        td = td_next
    return out


@pytest.mark.parametrize(
    ("make", "exact"),
    [
        (_pixelworld, True),
        (lambda b, s: _pixelworld(b, s, noise=0.1), True),
        (_lqr, False),
        (_tetherball, True),
    ],
    ids=["pixelworld", "pixelworld_noise", "lqr", "tetherball"],
)
def test_block_seeded_env_replays_each_seed_alone(make, exact):
    """Block k of an env seeded with K seeds is the env of seed k alone, twice over (a second
    reset draws the next episodes of each block's own streams): bit for bit, except the LQR's
    observation, whose mixing matmul rounds differently for another number of rows (1e-7)."""
    rows = 4
    together = make(rows * len(SEEDS), SEEDS)
    alone = [make(rows, s) for s in SEEDS]
    steps = 3 if together.batch_size[0] and "Tetherball" not in type(together).__name__ else 1
    n_actions = together.action_spec.shape[-1]
    scale = together.action_spec.high.max().item()
    for _ in range(2):
        actions = (torch.rand(rows * len(SEEDS), steps, n_actions) * 2 - 1) * scale
        joint = _rollout(together, actions, steps)
        single = [
            _rollout(env, actions[k * rows : (k + 1) * rows], steps) for k, env in enumerate(alone)
        ]
        for t, td in enumerate(joint):
            expected = torch.cat([single[k][t] for k in range(len(SEEDS))])
            for key in expected.keys(True, True):
                got, want = td.get(key), expected.get(key)
                if exact or not want.is_floating_point():
                    assert torch.equal(got, want), (t, key)
                else:
                    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)


def test_block_rng_state_round_trip():
    env = _pixelworld(6, [1, 2, 3], noise=0.1)
    state = env.rng_state()
    first = env.reset().get("observation")
    env.set_rng_state(state)
    assert torch.equal(env.reset().get("observation"), first)
    with pytest.raises(ValueError, match="generators"):
        env.set_rng_state(state[:-1])


def test_seed_blocks():
    assert seed_blocks(5, 10) == [(5, 10)]
    assert seed_blocks(None, 10) == [(None, 10)]
    assert seed_blocks([1, 2], 10) == [(1, 5), (2, 5)]
    with pytest.raises(ValueError, match="equal seed blocks"):
        seed_blocks([1, 2, 3], 10)


@pytest.mark.parametrize(
    "make",
    [_pixelworld, lambda b, s: _pixelworld(b, s, noise=0.1), _lqr, _tetherball],
    ids=["pixelworld", "pixelworld_noise", "lqr", "tetherball"],
)
def test_block_rng_state_is_the_single_envs(make):
    """A block's generator states are those of the env of its seed alone, and setting them
    moves only that block (what a trial's checkpoint keeps and restores)."""
    together, alone = make(6, [4, 5, 6]), make(2, 5)
    together.reset()
    alone.reset()
    assert _same(together.rng_state(1), alone.rng_state())
    others = [together.rng_state(0), together.rng_state(2)]
    replacement = make(6, [7, 8, 9]).rng_state(1)
    together.set_rng_state(replacement, block=1)
    assert _same(together.rng_state(1), replacement)
    assert not _same(replacement, alone.rng_state())
    assert _same([*together.rng_state(0), *together.rng_state(2)], [*others[0], *others[1]])


def _same(states: list, expected: list) -> bool:
    """Generator states (tensors, or JSON strings for NumPy's) equal one by one."""
    return len(states) == len(expected) and all(
        torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b
        for a, b in zip(states, expected, strict=True)
    )

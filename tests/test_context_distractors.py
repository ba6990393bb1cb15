"""tetherball's distractor contexts (``task.context_distractors=K``,
rwdr.envs.tetherball.opponent): shapes, seeding, the turn unchanged, the imitation start on the
real context, the env checkers."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import check_env_specs

from rwdr.envs.context_features import ContextBasis
from rwdr.envs.tetherball.batched import TetherballBatchEnv
from rwdr.envs.tetherball.env import TetherballEnv
from rwdr.envs.tetherball.opponent import OPPONENT_LAYOUT, OpponentState, opponent_names
from tests.support.tetherball_start import imitation_start


def test_shapes_names_and_bounds():
    k = 13
    env = TetherballBatchEnv(3, seed=0, distractors=k)
    td = env.reset()
    assert td["observation"].shape == (3, 20 + k)
    assert env.observation_spec["observation"].shape == (3, 20 + k)
    assert env.observation_spec["observation"].is_in(td["observation"])
    names = opponent_names(k)
    assert len(set(names)) == k and names[len(OPPONENT_LAYOUT)] == "opponent1_joint_yaw"
    low, high = OpponentState(500, k, 1).bounds()
    values = OpponentState(500, k, 1).values()
    assert ((values >= low) & (values <= high)).all()
    # unit variance over the phases, times the amplitudes: high against the real context
    _, amplitude = np.array([p[1:] for p in OPPONENT_LAYOUT]).T
    spread = OpponentState(4000, len(OPPONENT_LAYOUT), 2).values().std(0)
    np.testing.assert_allclose(spread / amplitude, 1.0, atol=0.1)


def test_the_basis_takes_the_distractors_as_context():
    """Quadratic: the products of all 20 + K standardised variables, as a user's features."""
    k = 4
    env = TetherballBatchEnv(2, seed=0)
    basis = ContextBasis.for_simulator("quadratic", env.simulator, k)
    m = 20 + k
    assert basis.n_contexts == m and basis.dim == m + m * (m + 1) // 2
    distracted = TetherballBatchEnv(2, seed=0, distractors=k, features=basis)
    td = distracted.reset()
    assert td["observation"].shape == (2, basis.dim)
    expected = basis(distracted.contexts)
    assert torch.equal(td["observation"], torch.as_tensor(expected, dtype=torch.float32))


def test_seeding_same_seed_same_distractors_other_seed_other():
    def turns(seed, n=3):
        env = TetherballBatchEnv(2, seed=seed, distractors=6)
        out = []
        for _ in range(n):
            td = env.reset()
            out.append(td["observation"][:, 20:].clone())
        return torch.stack(out)

    same, again, other = turns(0), turns(0), turns(1)
    assert torch.equal(same, again)
    assert not torch.allclose(same, other)
    assert not torch.allclose(same[0], same[1])  # they move from turn to turn
    # smooth: consecutive turns are closer than turns of other rows
    assert (same[1] - same[0]).abs().mean() < (same[0, 0] - same[0, 1]).abs().mean()


def test_lockstep_blocks_and_rng_state():
    """K seeds: block k's distractors are those of the env of seed k alone; the rng state
    (what a checkpoint keeps) restores the turn counts."""
    both = TetherballBatchEnv(4, seed=[3, 5], distractors=5)
    alone = [TetherballBatchEnv(2, seed=s, distractors=5) for s in (3, 5)]
    joined = both.reset()["observation"]
    for k, env in enumerate(alone):
        assert torch.equal(joined[2 * k : 2 * k + 2], env.reset()["observation"])
    state = both.rng_state()
    assert len(state) == 3
    following = both.reset()["observation"]
    both.set_rng_state(state)
    assert torch.equal(both.reset()["observation"], following)
    block = both.rng_state(block=1)
    after = both.reset()["observation"][2:]
    both.set_rng_state(block, block=1)
    assert torch.equal(both.reset()["observation"][2:], after)


def test_same_seed_with_and_without_distractors_same_reward_for_a_fixed_action():
    """The issue's test: the distractors do not change the turn."""
    plain = TetherballBatchEnv(4, seed=7)
    distracted = TetherballBatchEnv(4, seed=7, distractors=40)
    rng = np.random.default_rng(0)
    for _ in range(2):  # two turns: the second reset too draws the same balls
        a, b = plain.reset(), distracted.reset()
        assert torch.equal(a["observation"], b["observation"][:, :20])
        action = torch.as_tensor(rng.uniform(-1.0, 1.0, (4, 24)) * 400.0, dtype=torch.float32)
        ra = plain.step(a.set("action", action))["next"]
        rb = distracted.step(b.set("action", action.clone()))["next"]
        assert torch.equal(ra["reward"], rb["reward"])
        for flag in ("returned", "hit", "unstable", "pole_hit"):
            assert torch.equal(ra[flag], rb[flag])


def test_env_checkers_pass_with_distractors():
    check_env_specs(TetherballBatchEnv(2, seed=0, distractors=7))
    env = TetherballEnv(context_distractors=7)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (27,) and env.observation_space.contains(obs)
    assert len(env.context_names) == 27
    batched = TetherballBatchEnv(1, seed=3, distractors=7).reset()["observation"][0]
    np.testing.assert_array_equal(obs, batched.numpy())  # the same turn and opponent
    again, _ = env.reset()
    assert not np.array_equal(again[20:], obs[20:])  # the opponent's next turn
    with pytest.raises(ValueError, match="context_distractors"):
        TetherballEnv(context_distractors=-1)


def _start(k: int, turns: int):
    """The imitation start with K distractors: its head and its return rate on ``turns``."""
    head, rate = imitation_start(
        turns, f"task.context_distractors={k}", "task.standardize_samples=500"
    )
    assert head.K.shape[1] == 20 + k
    return head, rate


def test_imitation_start_fits_on_the_real_context():
    """The start reads the 20 real variables (K = 0 on the distractors): the same controller,
    the same return rate as without distractors."""
    plain, plain_rate = _start(0, 16)
    head, rate = _start(10, 16)
    assert torch.count_nonzero(head.K[:, 20:]) == 0
    torch.testing.assert_close(head.K[:, :20], plain.K, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(head.k, plain.k, rtol=1e-5, atol=1e-6)
    assert rate == plain_rate and plain_rate > 0.5


# ------------------------------------------------------------------------ task.context_image
def _compose(*overrides):
    from hydra import compose, initialize_config_dir

    from rwdr.config import register_configs

    register_configs()
    conf = Path(__file__).resolve().parents[1] / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        return compose("config", overrides=["task=tetherball", *overrides])


_NO_GL_CHECK = """
import sys, torch
from tests.test_context_distractors import _compose
from rwdr.config import ConfigError
from rwdr.tasks import make_task
make_task(_compose().task, torch.device("cpu"))  # the default path never renders
try:
    make_task(_compose("task.context_image=4").task, torch.device("cpu"))
except ConfigError as error:
    print(error)
else:
    print("GL")
"""


def _child(code: str, **env) -> subprocess.CompletedProcess:
    """``code`` in a fresh Python (MuJoCo's GL backend is chosen once per process, and GLFW
    aborts the process on a second failed context)."""
    env = {k: v for k, v in {**os.environ, **env}.items() if v is not None}
    return subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        cwd=Path(__file__).resolve().parents[1],
    )


def test_context_image_without_a_renderer_is_one_config_line(monkeypatch):
    """MuJoCo's renderer failing (stubbed here: no GL context is touched in the test process):
    one ConfigError line at the task's making, and MuJoCo is not asked a second time."""
    import mujoco

    from rwdr.config import ConfigError
    from rwdr.envs.tetherball import vision
    from rwdr.tasks import make_task

    calls = []

    def no_gl(*args):
        calls.append(args)
        raise mujoco.FatalError("an OpenGL platform library has not been loaded\nmore")

    monkeypatch.setattr(vision.mujoco, "Renderer", no_gl)
    monkeypatch.setattr(vision, "_FAILED", None)
    for _ in range(2):
        with pytest.raises(ConfigError) as raised:
            make_task(_compose("task.context_image=4").task, torch.device("cpu"))
        message = str(raised.value)
        assert "\n" not in message and "MUJOCO_GL=egl" in message, message
        assert message.startswith("task.context_image needs MuJoCo's offscreen renderer")
    assert len(calls) == 1
    with pytest.raises(ConfigError, match="context_features=linear only"):
        make_task(
            _compose("task.context_image=4", "task.context_features=quadratic").task,
            torch.device("cpu"),
        )
    make_task(_compose().task, torch.device("cpu"))  # the default path never renders
    assert len(calls) == 1


@pytest.mark.slow
def test_context_image_without_gl_fails_with_one_clear_line():
    """~5-13 s (a child process without MUJOCO_GL or a display): the real failure."""
    done = _child(_NO_GL_CHECK, MUJOCO_GL=None, DISPLAY=None, PYOPENGL_PLATFORM=None)
    assert done.returncode == 0, done.stderr
    out = done.stdout.strip()
    if out == "GL":
        pytest.skip("an OpenGL context is available without MUJOCO_GL here")
    assert "\n" not in out and "MUJOCO_GL=egl" in out and "task.context_image" in out, out


_IMAGE_CHECK = """
import numpy as np, torch
from rwdr.envs.tetherball.batched import TetherballBatchEnv
from torchrl.envs.utils import check_env_specs
plain, seen = TetherballBatchEnv(3, seed=5), TetherballBatchEnv(3, seed=5, distractors=2, image=4)
a, b = plain.reset(), seen.reset()
assert b["observation"].shape == (3, 20 + 2 + 16), b["observation"].shape
assert torch.equal(a["observation"], b["observation"][:, :20])
pixels = b["observation"][:, 22:]
assert ((pixels >= 0) & (pixels <= 1)).all() and pixels.std() > 0.05
action = torch.full((3, 24), 100.0)
ra = plain.step(a.set("action", action))["next", "reward"]
rb = seen.step(b.set("action", action.clone()))["next", "reward"]
assert torch.equal(ra, rb)
check_env_specs(TetherballBatchEnv(2, seed=0, image=4))
print("ok")
"""


@pytest.mark.slow
def test_context_image_with_egl():
    """~5 s (a child process with MUJOCO_GL=egl): shapes, the turn unchanged, the specs."""
    done = _child(_IMAGE_CHECK, MUJOCO_GL="egl")
    if done.returncode and "AssertionError" not in done.stderr:
        pytest.skip(f"no EGL here: {done.stderr.strip().splitlines()[-1]}")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().endswith("ok")

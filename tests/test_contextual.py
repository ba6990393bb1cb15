"""Contextual episodic REPS (tetherball's learner): the episode window, the refit on a planted
linear-quadratic contextual problem, unstable turns, and the tetherball task end to end."""

import json
import math

import pytest
import torch
from tensordict import TensorDict

from rwdr.contextual import ContextualRefitStepper, EpisodeWindow
from rwdr.objectives import make_algorithm
from rwdr.policies import LinearGaussianHead
from rwdr.reducers import make_reducer
from tests.support.cli import read_metrics, rwdr_train, rwdr_train_in_process


def test_window_keeps_the_last_episodes_in_order():
    window = EpisodeWindow(5)
    for start in (0, 3, 6):
        values = torch.arange(start, start + 3.0)
        window.add(values[:, None], values[:, None], values)
    assert len(window) == 5
    assert window.returns.tolist() == [4.0, 5.0, 6.0, 7.0, 8.0]
    restored = EpisodeWindow(5)
    restored.load_state_dict(window.state_dict())
    assert torch.equal(restored.contexts, window.contexts)


def one_step_batch(contexts, actions, rewards, unstable=None) -> TensorDict:
    n = contexts.shape[0]
    unstable = torch.zeros(n, 1, dtype=torch.bool) if unstable is None else unstable[:, None]
    return TensorDict(
        observation=contexts,
        action=actions,
        next=TensorDict(
            observation=contexts,
            reward=rewards[:, None],
            unstable=unstable,
            returned=(rewards > -0.5)[:, None],
            batch_size=[n],
        ),
        batch_size=[n],
    )


def make_stepper(n_contexts: int, n_actions: int, capacity: int, reducer="none"):
    head = LinearGaussianHead(n_contexts, n_actions, covariance="full", init_std=1.0)
    stepper = ContextualRefitStepper(
        make_algorithm("reps", epsilon=0.9),
        make_reducer(reducer, n_contexts),
        head,
        EpisodeWindow(capacity),
        {"return_rate": "returned", "unstable_rate": "unstable"},
        exclude_key="unstable",
    )
    return stepper, head


def test_refit_learns_a_planted_contextual_linear_map():
    """r = -|theta - M s|^2: contextual REPS must move K towards M and raise the return."""
    generator = torch.Generator().manual_seed(0)
    M = torch.tensor([[1.0, -0.5, 0.0], [0.3, 0.8, -1.0]])
    stepper, head = make_stepper(3, 2, capacity=300)
    torch.manual_seed(0)
    first = None
    for _ in range(40):
        s = torch.randn(60, 3, generator=generator)
        loc, scale_tril = head(s)
        theta = torch.distributions.MultivariateNormal(loc, scale_tril=scale_tril).sample()
        reward = -((theta - s @ M.T) ** 2).sum(-1)
        stepper.step(None, one_step_batch(s, theta, reward))
        first = first if first is not None else stepper.last["train_return"]
    assert stepper.last["sample_kl"] <= 0.9 * (1 + 1e-3)
    assert (head.K - M).abs().max() < 0.25
    assert stepper.last["train_return"] > 0.2 * first  # returns are negative: 5x closer to 0
    assert stepper.skipped_total == 0


def test_unstable_turns_are_counted_and_left_out_of_the_fit():
    stepper, _ = make_stepper(3, 2, capacity=100)
    s, theta = torch.randn(10, 3), torch.randn(10, 2)
    reward = -theta.pow(2).sum(-1)
    reward[[2, 7]] = math.nan
    unstable = torch.zeros(10, dtype=torch.bool)
    unstable[[2, 7]] = True
    stepper.step(None, one_step_batch(s, theta, reward, unstable))
    assert len(stepper.window) == 8 and torch.isfinite(stepper.window.returns).all()
    assert stepper.last["train_unstable_rate"] == pytest.approx(0.2)
    assert math.isfinite(stepper.last["train_return"])


TINY_TETHERBALL = [
    "task=tetherball",
    "task.episodes=8",
    "task.keep_episodes=16",
    "task.demonstrations=4",
    "task.nthread=1",
    "eval.episodes=6",
    "eval.every=2",
    "task.standardize_samples=200",
    "log.progress=false",
]


@pytest.mark.parametrize(  # the identity and plain PCA (rwPCA with equal weights) in make test-slow
    "reducer",
    [pytest.param(r, marks=pytest.mark.slow) for r in ("none", "pca")]
    + ["rwpca", "pre_pca", "cmi"],
)
def test_tetherball_runs_with_every_reducer(tmp_path, reducer):
    """Also with the preset's dims_rule=controller, which pre_pca, cmi and none ignore."""
    overrides = (
        *TINY_TETHERBALL,
        "iterations=2",
        f"reducer={reducer}",
        *(["reducer.pretrain_samples=200"] if reducer == "pre_pca" else []),
        f"hydra.run.dir={tmp_path}",
    )
    code, stderr = rwdr_train_in_process(*overrides)
    assert code == 0, stderr[-3000:]
    rows = read_metrics(tmp_path)
    assert [int(r["episodes"]) for r in rows] == [8, 16]
    for split in ("train", "eval"):
        assert {f"{split}_return_rate", f"{split}_hit_rate", f"{split}_unstable_rate"} <= set(
            rows[0]
        )
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["config"]["algo"]["epsilon"] == 0.9
    assert summary["config"]["policy"]["covariance"] == "full"
    assert 1 <= summary["dims"] <= 20


def test_tetherball_resume_continues_the_window_exactly(tmp_path):
    for overrides in (
        ["iterations=4", f"hydra.run.dir={tmp_path / 'whole'}"],
        ["iterations=2", f"hydra.run.dir={tmp_path / 'part'}"],
        ["iterations=4", "resume=true", f"hydra.run.dir={tmp_path / 'part'}"],
    ):
        code, stderr = rwdr_train_in_process(*TINY_TETHERBALL, *overrides)
        assert code == 0, stderr[-3000:]

    def strip(rows):
        return [{k: v for k, v in r.items() if k != "seconds"} for r in rows]

    assert strip(read_metrics(tmp_path / "part")) == strip(read_metrics(tmp_path / "whole"))


@pytest.mark.slow
def test_first_tetherball_refit_keeps_the_imitation_start(tmp_path):
    """The first refit (once the 450-turn window is full, trust region on) does not lower the
    start's noise-free return rate by more than 0.05 (seed 0, 200 turns). On the plain refit
    after 50 turns the start fell from ~0.90 to 0.4-0.6."""
    first_refit = 9  # 450 / 50 turns
    rwdr_train(
        "task=tetherball",
        f"iterations={first_refit}",
        f"eval.every={first_refit}",
        "eval.episodes=200",
        "log.progress=false",
        f"hydra.run.dir={tmp_path}",
    )
    start, *rows = read_metrics(tmp_path, include_start=True)
    assert all(r["kl"] == "" for r in rows[:-1]) and rows[-1]["kl"] != ""  # waited, then refit
    before, after = float(start["eval_return_rate"]), float(rows[-1]["eval_return_rate"])
    assert after >= before - 0.05, (before, after)


@pytest.mark.slow  # a separate process and an EGL context
def test_tetherball_evaluation_turn_is_drawn_or_said_once(tmp_path):
    """With an OpenGL context the turn is a TensorBoard filmstrip; without one, one line says
    so and the run goes on (a separate process: a failed GL start can spoil a process's next)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    overrides = [*TINY_TETHERBALL, "iterations=2", "eval.every=1", "log.video_every=1"]
    result = rwdr_train(*overrides, "log.video_frames=3", f"hydra.run.dir={tmp_path}")
    events = EventAccumulator(str(tmp_path / "tensorboard"), size_guidance={"images": 0})
    events.Reload()
    said = result.stderr.count("evaluation episodes are not drawn")
    if "eval/episode" in events.Tags()["images"]:
        assert said == 0 and [e.step for e in events.Images("eval/episode")] == [8, 16]
        assert events.Images("eval/episode")[0].height == 240  # one 320 x 240 row of 3 frames
    else:
        assert said == 1, result.stderr[-2000:]

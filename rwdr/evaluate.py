"""Noise-free evaluation: batched episodes of the mean action, returns and success rates."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rwdr.refit import NonFiniteBatchError

_STEP_KEYS = ("reward", "done", "terminated", "truncated")


class NonFiniteEvaluationError(NonFiniteBatchError):
    """Evaluation episodes with NaN or infinite returns: checked like a training batch, so that
    the run stops (exit status 3) instead of writing NaN into metrics.csv and summary.json."""


def evaluate(
    env: EnvBase,
    policy: TensorDictModuleBase,
    horizon: int,
    success_keys: dict[str, str] | None = None,
    exclude_key: str | None = None,
) -> dict[str, float]:
    """One episode per env row with the deterministic (mean) action.

    Steps are not stored (1000 x 1000 pixel frames would not fit): returns and per-episode
    success flags (``any`` of each key in ``success_keys`` before the episode ended) are summed
    on the fly. Episodes flagged by ``exclude_key`` are left out of the return (not the rates).
    Returns ``{"return": mean, "return_std": std, <metric>: rate, ...}``.
    """
    return evaluate_trials(env, policy, horizon, 1, success_keys, exclude_key)[0]


@torch.no_grad()
def evaluate_trials(
    env: EnvBase,
    policy: TensorDictModuleBase,
    horizon: int,
    trials: int,
    success_keys: dict[str, str] | None = None,
    exclude_key: str | None = None,
) -> list[dict[str, float]]:
    """:func:`evaluate` of ``trials`` trials in lockstep: the env's rows are ``trials`` equal
    blocks (block k trial k's episodes, its controller the policy's k-th); one result a trial."""
    success_keys = success_keys or {}
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        rows = td.batch_size[0]
        total = torch.zeros(rows, device=td.device)
        alive = torch.ones(rows, dtype=torch.bool, device=td.device)
        hits = {name: torch.zeros_like(alive) for name in success_keys}
        excluded = torch.zeros_like(alive)
        for _ in range(horizon):
            td = env.step(policy(td))
            nxt: TensorDictBase = td.get("next")
            total += torch.where(alive, nxt.get("reward").reshape(rows), 0.0)
            for name, key in success_keys.items():
                hits[name] |= alive & nxt.get(key).reshape(rows)
            if exclude_key is not None:
                excluded |= alive & nxt.get(exclude_key).reshape(rows)
            alive &= ~nxt.get("done").reshape(rows)
            if not alive.any():
                break
            td = nxt.exclude(*_STEP_KEYS)
    results = []
    for k in range(trials):
        block = slice(k * rows // trials, (k + 1) * rows // trials)
        returns = total[block]
        if exclude_key is not None:  # e.g. unstable turns: their rate is a success key
            returns = returns[~excluded[block]]
        bad = int((~torch.isfinite(returns)).sum())
        if bad:  # a NaN or inf reward of a step before the episode ended
            trial = f" of trial {k}" if trials > 1 else ""
            raise NonFiniteEvaluationError(
                f"evaluation{trial}: {bad} of {returns.numel()} episodes have a non-finite "
                "return (NaN or infinite rewards); the run stopped before writing the evaluation"
            )
        result = {"return": returns.mean().item(), "return_std": returns.std(correction=0).item()}
        result.update({name: hit[block].float().mean().item() for name, hit in hits.items()})
        results.append(result)
    return results


def evaluation_columns(evaluation: dict[str, float]) -> dict[str, float]:
    """:func:`evaluate`'s result as metrics.csv columns: ``eval_return``, ``eval_<metric>``."""
    return {
        "eval_return" if key == "return" else f"eval_{key}": value
        for key, value in evaluation.items()
    }


@torch.no_grad()
def episode_observations(env: EnvBase, policy: TensorDictModuleBase, horizon: int) -> torch.Tensor:
    """The observations [T, n] of one noise-free episode of row 0 (until it ends)."""
    frames = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        frames.append(td.get("observation")[0].clone())
        for _ in range(horizon):
            td = env.step(policy(td))
            nxt: TensorDictBase = td.get("next")
            frames.append(nxt.get("observation")[0].clone())
            if bool(nxt.get("done").reshape(-1)[0]):
                break
            td = nxt.exclude(*_STEP_KEYS)
    return torch.stack(frames)

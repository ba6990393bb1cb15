"""Contextual episodic REPS (paper Sec. IV-B, tetherball) as the Trainer's optimisation step.

Each episode is one step: the env's observation is the context s, the action the episode's
parameters theta (e.g. DMP weights), the reward the episode's return J. The refit keeps the last
``capacity`` episodes (the paper: 50 new per iteration, the last 450 kept), computes contextual
REPS weights with the value ``V(s) = v . [1, phi~(s)]`` on the reduced context, refits the
reducer on the contexts and the upper-level policy ``N(k + K phi~(s), Sigma)`` on the kept
episodes by weighted maximum likelihood.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.trainers import Trainer

from rwdr.refit import RefitStepper, check_finite_batch


class EpisodeWindow:
    """The last ``capacity`` episodes: contexts [N, m], actions [N, p], returns [N]."""

    def __init__(self, capacity: int):
        if capacity <= 0:
            raise ValueError(f"capacity={capacity}: must be positive")
        self.capacity = capacity
        self.contexts = self.actions = self.returns = None

    def add(self, contexts: torch.Tensor, actions: torch.Tensor, returns: torch.Tensor) -> None:
        if self.contexts is not None:
            contexts = torch.cat([self.contexts, contexts])
            actions = torch.cat([self.actions, actions])
            returns = torch.cat([self.returns, returns])
        keep = slice(-self.capacity, None)
        self.contexts, self.actions, self.returns = contexts[keep], actions[keep], returns[keep]

    def __len__(self) -> int:
        return 0 if self.returns is None else self.returns.shape[0]

    def state_dict(self) -> dict:
        return {"contexts": self.contexts, "actions": self.actions, "returns": self.returns}

    def load_state_dict(self, state: dict) -> None:
        self.contexts, self.actions, self.returns = (
            state["contexts"],
            state["actions"],
            state["returns"],
        )


class ContextualRefitStepper(RefitStepper):
    """Algorithm 1 for one-step episodes: weights over the kept episodes, reducer, policy."""

    def __init__(
        self,
        algorithm,
        reducer,
        head,
        window: EpisodeWindow,
        success_keys,
        exclude_key,
        trust_region=None,
        min_window: int = 1,
    ):
        super().__init__(
            algorithm,
            reducer,
            head,
            1,
            success_keys,
            use_time_features=False,
            trust_region=trust_region,
        )
        self.window = window
        self.min_window = min_window  # no refit before the window holds this many episodes
        self.exclude_key = exclude_key  # flagged turns (unstable) stay out of the fit

    def step(self, trainer: Trainer, batch: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            return self._refit_contextual(batch.reshape(-1))

    def _refit_contextual(self, batch: TensorDictBase) -> TensorDictBase:
        """``batch`` [B]: one step per episode (reset contexts, actions, returns)."""
        self.iterations_done += 1
        rates = {
            f"train_{name}": batch.get(("next", key)).float().mean().item()
            for name, key in self.success_keys.items()
        }
        if self.exclude_key is not None:
            batch = batch[~batch.get(("next", self.exclude_key)).reshape(-1)]
        check_finite_batch(batch, self.iterations_done)
        returns = batch.get(("next", "reward")).reshape(-1)
        self.window.add(batch.get("observation"), batch.get("action"), returns)
        if len(self.window) < self.min_window:
            return self._wait(returns, rates)
        contexts, actions, kept = self.window.contexts, self.window.actions, self.window.returns
        reduced = self.reducer(contexts)  # V's features, and the old controller's in the KL
        with torch.enable_grad():  # the dual is minimised by L-BFGS with autograd
            result = self.algorithm.solve(kept, features=reduced)
        self._record(result, returns, len(self.window), rates)
        return self._refit_controller(result, contexts, actions, kept, reduced)

    def _wait(self, returns: torch.Tensor, rates: dict) -> TensorDictBase:
        """An iteration that only fills the window: the controller is kept, nothing is fitted."""
        no_dual = dict.fromkeys(("eta", "kl", "ess"), math.nan)
        self._record(no_dual, returns, len(self.window), rates)
        return self._controller_kept(skipped=0)

    def state_dict(self) -> dict:
        return {**super().state_dict(), "window": self.window.state_dict()}

    def load_state_dict(self, state_dict) -> None:
        super().load_state_dict(state_dict)
        self.window.load_state_dict(state_dict["window"])

"""Algorithm 1, steps 2-6, for step-based tasks (``docs/method.md``, "Algorithm 1").

:class:`RefitStepper` is the TorchRL Trainer's optimisation step, a closed-form update with no
optimiser. Read :meth:`RefitStepper._refit` top to bottom: the batch's episodes, the REPS
or RWR weights, then :meth:`RefitStepper._refit_controller`: the reducer on the weighted
samples, the weighted-ML controller refit on the reduced features, and its projection into the
trust region. The refit happens in place, so the collector samples the new controller in the
next batch. ``rwdr.contextual`` does the same for one-step (contextual episodic) tasks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.trainers import OptimizationStepper, Trainer

from rwdr.policies import LinearGaussianHead, controller_kl
from rwdr.reducers.dims_rules import CONTROLLER_DIMS_RULES, significant_refit
from rwdr.trust_region import TrustRegion, whitened, whitened_means

EPISODE_SELECTIONS = ("complete", "first")  # task.refit_episodes


def first_episode_mask(done: torch.Tensor) -> torch.Tensor:
    """[B, T] bool: the steps of each row's first episode (rows start a fresh episode)."""
    done = done.long()
    return (done.cumsum(-1) - done) == 0


def complete_episodes_mask(done: torch.Tensor) -> torch.Tensor:
    """[B, T] bool: the steps of every episode that ended within the batch (a row's last,
    unfinished episode is left out; rows start a fresh episode)."""
    return done.flip(-1).cumsum(-1).flip(-1) > 0


def episode_mask(done: torch.Tensor, selection: str) -> torch.Tensor:
    """The steps the refit keeps: ``"complete"`` episodes or each row's ``"first"``
    (docs/method.md, "Gymnasium tasks": why both)."""
    if selection == "complete":
        return complete_episodes_mask(done)
    if selection == "first":
        return first_episode_mask(done)
    raise ValueError(f"episode selection must be one of {EPISODE_SELECTIONS}; got {selection!r}")


def episode_starts(done: torch.Tensor) -> torch.Tensor:
    """[B, T] bool: the first step of each episode (step 0, and every step after a done)."""
    starts = torch.zeros_like(done, dtype=torch.bool)
    starts[..., 0] = True
    starts[..., 1:] = done[..., :-1].bool()
    return starts


def returns_to_go(
    reward: torch.Tensor, valid: torch.Tensor, done: torch.Tensor | None = None
) -> torch.Tensor:
    """[B, T] undiscounted Monte-Carlo return from each step to the end of its episode.

    ``done`` [B, T] marks the episodes' last steps, so that a row holding several episodes sums
    each on its own; without it, the valid steps of a row are one episode.
    """
    masked = torch.where(valid, reward, torch.zeros_like(reward))
    to_row_end = masked.flip(-1).cumsum(-1).flip(-1)
    if done is None:
        return to_row_end
    steps = reward.shape[-1]
    index = torch.arange(steps, device=reward.device).expand_as(reward)
    ends = torch.where(done.bool(), index, steps)
    next_end = ends.flip(-1).cummin(-1).values.flip(-1)  # the step its episode ends on
    padded = torch.cat([to_row_end, torch.zeros_like(to_row_end[..., :1])], -1)
    after = padded.gather(-1, (next_end + 1).clamp(max=steps))  # what later episodes add
    return to_row_end - after


def episode_ids(step: torch.Tensor) -> torch.Tensor:
    """[N] the episode of each of a batch's flat samples (an episode's steps are contiguous
    and its first has step count 0)."""
    return (step.reshape(-1) == 0).long().cumsum(0) - 1


def time_features(step: torch.Tensor, horizon: int) -> torch.Tensor:
    """[N, 3]: t/T, (t/T)^2, (t/T)^3: V must see the time (docs/method.md, "Hazards")."""
    tau = step.float().reshape(-1, 1) / horizon
    return torch.cat([tau, tau**2, tau**3], -1)


@dataclass
class EpisodeBatch:
    """The flat samples of one iteration's first episodes, and per-episode statistics."""

    samples: TensorDictBase  # [N]: observation, action, next/*, return_to_go, step_count
    episode_returns: torch.Tensor  # [episodes]
    successes: dict[str, float] = field(default_factory=dict)  # train success rates


def episode_batch(
    batch: TensorDictBase, success_keys: dict[str, str], selection: str = "complete"
) -> EpisodeBatch:
    """[B, T] collector batch -> the steps of its ``selection`` of episodes (every complete
    one, or each row's first), flattened, with each step's return to go; the success rates
    are the fractions of those episodes in which each key was ever true."""
    done = batch.get(("next", "done")).squeeze(-1)
    valid = episode_mask(done, selection)
    starts = episode_starts(done) & valid
    reward = batch.get(("next", "reward")).squeeze(-1)
    batch = batch.clone(False)
    rtg = returns_to_go(reward, valid, done)
    batch.set("return_to_go", rtg.unsqueeze(-1))
    successes = {}
    for name, key in success_keys.items():
        hits = returns_to_go(batch.get(("next", key)).squeeze(-1).float(), valid, done)
        successes[name] = (hits[starts] > 0).float().mean().item()
    return EpisodeBatch(samples=batch[valid], episode_returns=rtg[starts], successes=successes)


class NonFiniteBatchError(RuntimeError):
    """A collected batch with NaN or infinite rewards or observations: the run must stop."""


def check_finite_batch(samples: TensorDictBase, iteration: int) -> None:
    for key in ("observation", ("next", "reward"), ("next", "observation")):
        values = samples.get(key)
        if torch.isfinite(values.sum()):  # a NaN or inf entry makes the sum non-finite
            continue
        bad = int((~torch.isfinite(values)).sum())
        if bad:
            name = key if isinstance(key, str) else "/".join(key)
            raise NonFiniteBatchError(
                f"iteration {iteration}: {bad} non-finite values in {name!r} of the collected "
                "batch; the run stopped before the refit"
            )


class RefitStepper(OptimizationStepper):
    """Algorithm 1, steps 2-6: weights, reducer refit, weighted-ML controller refit."""

    def __init__(
        self,
        algorithm,
        reducer: torch.nn.Module,
        head: LinearGaussianHead,
        horizon: int,
        success_keys: dict[str, str],
        use_time_features: bool,
        trust_region: TrustRegion | None = None,
        episode_selection: str = "complete",
    ):
        self.algorithm = algorithm
        self.episode_selection = episode_selection  # which of a batch's episodes are refitted
        self.trust_region = trust_region  # None: the paper's plain weighted-ML refit
        self.reducer = reducer
        self.head = head
        self.horizon = horizon
        self.success_keys = success_keys
        self.use_time_features = use_time_features
        self.skipped_total = 0
        self.iterations_done = 0
        self.last: dict[str, float] = {}
        self.last_weights: torch.Tensor | None = None  # the last refit's sample weights

    def histograms(self) -> dict[str, torch.Tensor | None]:
        """The iteration's TensorBoard histograms (rwdr.hooks.IterationLog)."""
        weights = self.last_weights
        return {
            # d_i / mean(d): 1 for a uniform weighting, so that iterations compare
            "reps/weights": None if weights is None else weights / weights.mean(),
            "controller/std": self.head.covariance_matrix.diagonal().sqrt(),
        }

    def _value_features(self, observation, step, reduced=None) -> torch.Tensor:
        """psi = [phi~(x), time features]; ``reduced`` = phi~(x) when already computed."""
        psi = self.reducer(observation) if reduced is None else reduced
        if self.use_time_features:
            psi = torch.cat([psi, time_features(step, self.horizon).to(psi)], -1)
        return psi

    def step(self, trainer: Trainer, batch: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            return self._refit(batch)

    def _refit(self, batch: TensorDictBase) -> TensorDictBase:
        episodes = episode_batch(batch, self.success_keys, self.episode_selection)
        samples = episodes.samples
        self.iterations_done += 1
        check_finite_batch(samples, self.iterations_done)
        phi = samples.get("observation")
        reduced = self.reducer(phi)  # also the old controller's features in the KL
        with torch.enable_grad():  # the dual is minimised by L-BFGS with autograd
            result = self.algorithm(self.dual_input(samples, reduced))
        rates = {f"train_{k}": v for k, v in episodes.successes.items()}
        self._record(result, episodes.episode_returns, samples.numel(), rates)
        returns = samples.get("return_to_go").squeeze(-1)
        steps = samples.get("step_count")
        return self._refit_controller(result, phi, samples.get("action"), returns, reduced, steps)

    def dual_input(self, samples: TensorDictBase, reduced=None) -> TensorDict:
        """What the REPS dual reads of a batch's refitted samples: psi of each state and of its
        next state, the return to go, the reward and termination (``reduced`` = phi~(x) when
        already computed)."""
        phi, step = samples.get("observation"), samples.get("step_count")
        return TensorDict(
            psi=self._value_features(phi, step, reduced),
            return_to_go=samples.get("return_to_go"),
            next=TensorDict(
                psi=self._value_features(samples.get(("next", "observation")), step + 1),
                reward=samples.get(("next", "reward")),
                terminated=samples.get(("next", "terminated")),
                batch_size=samples.batch_size,
            ),
            batch_size=samples.batch_size,
        )

    def _record(self, result, episode_returns, n_samples: int, rates: dict) -> None:
        """The iteration's training diagnostics (the metrics row's train and dual columns)."""
        self.last = {
            "train_return": episode_returns.mean().item(),
            "n_episodes": episode_returns.numel(),
            "samples": n_samples,
            "eta": float(result["eta"]),
            "sample_kl": float(result["kl"]),
            "ess": float(result["ess"]),
            **rates,
        }

    def _refit_controller(
        self, result, phi, actions, returns, reduced=None, steps=None
    ) -> TensorDictBase:
        """Algorithm 1, steps 5-6: the reducer on the weighted samples, then the controller,
        projected into the trust region KL(new || old) <= bound when one is set.

        ``reduced`` = phi~(phi) under the reducer before its refit, when already computed;
        ``steps`` [N] each sample's step count in its episode (None: each sample is an episode,
        as in the contextual case).
        """
        weights = result["weights"]
        self.last_weights = weights
        if bool(result["skipped"]) or not torch.isfinite(weights).all():
            return self._skip()

        old_head = self.head.snapshot()
        old_features = self.reducer(phi) if reduced is None else reduced
        old_reducer_state = {k: v.clone() for k, v in self.reducer.state_dict().items()}
        rule = getattr(self.reducer, "dims_rule", None)
        responses = self._exploration_responses(old_head, old_features, actions, steps)
        if rule in CONTROLLER_DIMS_RULES:
            controller = whitened_means(old_head, old_features)
            if rule == "union_refit":  # and what the refit would read on every feature
                refit = self._complete_features_refit(phi, actions, weights, steps)
                controller = torch.cat([controller, whitened(old_head, refit)], 1)
            self.reducer.fit(
                phi, weights, returns=returns, controller_means=controller, **responses
            )
        elif self.trust_region is not None and getattr(self.reducer, "holds_selection", False):
            # cmi: the features the old controller reads stay selected while it needs them, so
            # that the trust region's path starts within its bound (rwdr.reducers.cmi)
            controller = whitened_means(old_head, old_features)
            self.reducer.fit(phi, weights, returns=returns, controller_means=controller)
        else:
            self.reducer.fit(phi, weights, returns=returns, **responses)
        features = self.reducer(phi)
        fit = self.head.fit(features, actions, weights)
        if fit.get("skipped", False):
            self.reducer.load_state_dict(old_reducer_state)
            return self._skip()
        if self.trust_region is None:
            kl = kl_fit = float(controller_kl(self.head, features, old_head, old_features))
            step, infeasible = 1.0, 0
        else:
            projection = self.trust_region.apply(self.head, features, old_head, old_features)
            kl, kl_fit = projection.kl, projection.kl_fit
            step, infeasible = projection.alpha, int(not projection.feasible)
        self.last.update(
            kl=kl,
            kl_fit=kl_fit,
            tr_step=step,
            tr_infeasible=infeasible,
            log_det_sigma=self.head.log_det_covariance,
            dims=self.reducer.n_components,
            skipped=0,
        )
        return TensorDict(kl=torch.as_tensor(kl), eta=torch.as_tensor(self.last["eta"]))

    def _exploration_responses(self, old_head, old_features, actions, steps) -> dict:
        """``reducer.response_significance``'s inputs: each step's exploration noise whitened
        by the collecting controller's Sigma, ``L^-1 (a_t - mu(x_t))``, and its episode (none
        without the option, or without steps, as in the contextual case)."""
        if getattr(self.reducer, "response_significance", None) is None or steps is None:
            return {}
        noise = whitened(old_head, actions) - whitened_means(old_head, old_features)
        return {"exploration_noise": noise, "episodes": episode_ids(steps)}

    def _complete_features_refit(self, phi, actions, weights, steps=None) -> torch.Tensor:
        """[N, a]: the means of the weighted-ML controller fitted on the complete features
        (standardised where the reducer standardises), before any reduction
        (``dims_rule=union_refit``, docs/method.md "Dimension rules"); with
        ``reducer.refit_significance``, in its significant directions only, tested with each
        step or (``refit_significance_unit=episode``) each episode (from ``steps``) as one
        sample."""
        standardize = getattr(self.reducer, "standardize", None)
        complete = standardize(phi) if standardize is not None else phi
        head = self.head
        level = getattr(self.reducer, "refit_significance", None)
        if level is not None:
            by_episode = getattr(self.reducer, "refit_significance_unit", "step") == "episode"
            clusters = episode_ids(steps) if by_episode and steps is not None else None
            return significant_refit(complete, actions, weights, head.ridge, level, clusters)[0]
        refit = LinearGaussianHead(
            complete.shape[1],
            head.n_actions,
            head.covariance,
            ridge=head.ridge,
            min_std=head.min_std,
        ).to(complete.device)
        refit.fit(complete, actions, weights)
        return refit(complete)[0]

    def _skip(self) -> TensorDictBase:
        """Non-finite weights or fit: keep the controller (the guard) and count it."""
        self.skipped_total += 1
        return self._controller_kept(skipped=1)

    def _controller_kept(self, skipped: int) -> TensorDictBase:
        """The row's refit columns for an iteration that leaves the controller as it was."""
        self.last.update(
            kl=math.nan,
            kl_fit=math.nan,
            tr_step=math.nan,
            tr_infeasible=0,
            log_det_sigma=self.head.log_det_covariance,
            dims=self.reducer.n_components,
            skipped=skipped,
        )
        return TensorDict(kl=torch.as_tensor(math.nan), eta=torch.as_tensor(math.nan))

    def state_dict(self):
        return {"skipped_total": self.skipped_total, "iterations_done": self.iterations_done}

    def load_state_dict(self, state_dict):
        self.skipped_total = state_dict.get("skipped_total", 0)
        self.iterations_done = state_dict.get("iterations_done", 0)

"""The refit of Algorithm 1 as TorchRL trainer hooks.

:class:`RefitStepper` is the Trainer's optimisation step (a closed-form update, no optimiser):
REPS/RWR weights -> reducer.fit -> policy.fit, in place, so the collector samples the new
controller in the next batch. :class:`IterationLog` runs after it: evaluation, metrics.csv,
TensorBoard, the progress bar, and the convergence stop.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.trainers import OptimizationStepper, Trainer, TrainerHookBase

from rwdr.evaluate import evaluation_columns
from rwdr.policies import LinearGaussianHead, controller_kl
from rwdr.recorder import namespaced_scalars
from rwdr.trust_region import TrustRegion, whitened_means


def first_episode_mask(done: torch.Tensor) -> torch.Tensor:
    """[B, T] bool: the steps of each row's first episode (rows start a fresh episode)."""
    done = done.long()
    return (done.cumsum(-1) - done) == 0


def returns_to_go(reward: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """[B, T] undiscounted Monte-Carlo return from each step to the end of its episode."""
    masked = torch.where(valid, reward, torch.zeros_like(reward))
    return masked.flip(-1).cumsum(-1).flip(-1)


def time_features(step: torch.Tensor, horizon: int) -> torch.Tensor:
    """[N, 3]: t/T, (t/T)^2, (t/T)^3 (SPEC §5: V must see the time on finite horizons)."""
    tau = step.float().reshape(-1, 1) / horizon
    return torch.cat([tau, tau**2, tau**3], -1)


@dataclass
class EpisodeBatch:
    """The flat samples of one iteration's first episodes, and per-episode statistics."""

    samples: TensorDictBase  # [N]: observation, action, next/*, return_to_go, step_count
    episode_returns: torch.Tensor  # [episodes]
    successes: dict[str, float] = field(default_factory=dict)  # train success rates


def episode_batch(batch: TensorDictBase, success_keys: dict[str, str]) -> EpisodeBatch:
    """[B, T] collector batch -> the first episode of each row, flattened."""
    done = batch.get(("next", "done")).squeeze(-1)
    valid = first_episode_mask(done)
    reward = batch.get(("next", "reward")).squeeze(-1)
    batch = batch.clone(False)
    rtg = returns_to_go(reward, valid)
    batch.set("return_to_go", rtg.unsqueeze(-1))
    successes = {
        name: (batch.get(("next", key)).squeeze(-1) & valid).any(-1).float().mean().item()
        for name, key in success_keys.items()
    }
    return EpisodeBatch(samples=batch[valid], episode_returns=rtg[:, 0], successes=successes)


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
    ):
        self.algorithm = algorithm
        self.trust_region = trust_region  # None: the paper's plain weighted-ML refit
        self.reducer = reducer
        self.head = head
        self.horizon = horizon
        self.success_keys = success_keys
        self.use_time_features = use_time_features
        self.skipped_total = 0
        self.iterations_done = 0
        self.last: dict[str, float] = {}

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
        episodes = episode_batch(batch, self.success_keys)
        samples = episodes.samples
        self.iterations_done += 1
        check_finite_batch(samples, self.iterations_done)
        phi, step = samples.get("observation"), samples.get("step_count")
        reduced = self.reducer(phi)  # also the old controller's features in the KL
        dual_input = TensorDict(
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
        with torch.enable_grad():  # the dual is minimised by L-BFGS with autograd
            result = self.algorithm(dual_input)
        rates = {f"train_{k}": v for k, v in episodes.successes.items()}
        self._record(result, episodes.episode_returns, samples.numel(), rates)
        returns = samples.get("return_to_go").squeeze(-1)
        return self._refit_controller(result, phi, samples.get("action"), returns, reduced)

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

    def _refit_controller(self, result, phi, actions, returns, reduced=None) -> TensorDictBase:
        """Algorithm 1, steps 5-6: the reducer on the weighted samples, then the controller,
        projected into the trust region KL(new || old) <= bound when one is set.

        ``reduced`` = phi~(phi) under the reducer before its refit, when already computed.
        """
        weights = result["weights"]
        if bool(result["skipped"]) or not torch.isfinite(weights).all():
            return self._skip()

        old_head = self.head.snapshot()
        old_features = self.reducer(phi) if reduced is None else reduced
        old_reducer_state = {k: v.clone() for k, v in self.reducer.state_dict().items()}
        if getattr(self.reducer, "dims_rule", None) == "controller":
            controller = whitened_means(old_head, old_features)
            self.reducer.fit(phi, weights, returns=returns, controller_means=controller)
        else:
            self.reducer.fit(phi, weights, returns=returns)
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

    def _skip(self) -> TensorDictBase:
        """Non-finite weights or fit: keep the controller (SPEC §5 guard) and count it."""
        self.skipped_total += 1
        self.last.update(
            kl=math.nan,
            kl_fit=math.nan,
            tr_step=math.nan,
            tr_infeasible=0,
            log_det_sigma=self.head.log_det_covariance,
            dims=self.reducer.n_components,
            skipped=1,
        )
        return TensorDict(kl=torch.as_tensor(math.nan), eta=torch.as_tensor(math.nan))

    def state_dict(self):
        return {"skipped_total": self.skipped_total, "iterations_done": self.iterations_done}

    def load_state_dict(self, state_dict):
        self.skipped_total = state_dict.get("skipped_total", 0)
        self.iterations_done = state_dict.get("iterations_done", 0)


class IterationLog(TrainerHookBase):
    """After each refit: evaluate when due, write the row, update the bar, stop on convergence."""

    def __init__(
        self,
        stepper: RefitStepper,
        evaluator,
        recorder,
        config,
        progress=None,
        tensorboard=None,
        components=None,
    ):
        self.stepper = stepper
        self.evaluator = evaluator  # () -> dict of eval metrics
        self.recorder = recorder  # MetricsCSV
        self.config = config
        self.progress = progress
        self.tensorboard = tensorboard
        self.components = components  # (step) -> None, draws the reducer's components
        self.iteration = 0
        self.env_steps = 0
        self.episodes = 0
        self.converged = False
        self.eval_history: list[float] = []
        self.last_row: dict = {}
        self.start_row: dict = {}  # row 0 (evaluate_start), when written
        self._clock = time.perf_counter()

    def __call__(self, batch: TensorDictBase | None = None):
        trainer: Trainer = self._trainer
        self.iteration += 1
        last = self.stepper.last
        self.env_steps += batch.numel()
        self.episodes += last["n_episodes"]
        kl = last.get("kl", math.nan)
        converged = (
            self.config.stop_on_convergence and math.isfinite(kl) and kl < self.config.kl_stop
        )
        final = converged or self.iteration >= self.config.iterations
        row = {
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            **last,
        }
        if self.iteration % self.config.eval.every == 0 or final:
            row.update(self._evaluation())
            self.eval_history.append(row["eval_return"])
        row["seconds"] = time.perf_counter() - self._clock
        self._clock = time.perf_counter()
        self.recorder.write(row)
        self.last_row = row
        if self.tensorboard is not None:
            self._log_tensorboard(row)
        if self.progress is not None:
            self.progress.update(1)
            self.progress.set_postfix(
                ret=f"{row['train_return']:.1f}", dims=row["dims"], kl=f"{kl:.3g}", refresh=False
            )
        if converged:
            self.converged = True
            trainer.request_stop(f"controller KL {kl:.3g} < {self.config.kl_stop}")
        elif self.iteration >= self.config.iterations:
            trainer.request_stop("iterations done")

    def evaluate_start(self, dims: int | None) -> dict:
        """Row 0: the controller before any refit, evaluated, so every curve shows its start."""
        row = {"iteration": 0, "env_steps": 0, "episodes": 0, "dims": dims}
        row.update(self._evaluation())
        row["seconds"] = time.perf_counter() - self._clock
        self._clock = time.perf_counter()
        self.recorder.write(row)
        self.start_row = row
        if self.tensorboard is not None:
            self.tensorboard.scalars(namespaced_scalars(row, ["dims"]), 0)
        return row

    def _evaluation(self) -> dict:
        return evaluation_columns(self.evaluator())

    def _log_tensorboard(self, row: dict) -> None:
        step = row["env_steps"]
        train_keys = ["dims", "eta", "kl", "sample_kl", "ess", "skipped", "samples"]
        train_keys += ["kl_fit", "tr_step", "tr_infeasible", "log_det_sigma"]
        train_keys += [k for k in row if k.startswith("train_")]
        scalars = namespaced_scalars(row, train_keys)
        self.tensorboard.scalars(scalars, step)
        every = self.config.log.components_every
        if self.components is not None and (self.iteration == 1 or self.iteration % every == 0):
            self.components(step)

    def register(self, trainer: Trainer, name: str = "iteration_log"):
        self._trainer = trainer
        trainer.register_op("post_steps_log", self)
        trainer.register_module(name, self)

    def state_dict(self):
        return {
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "converged": self.converged,
            "eval_history": list(self.eval_history),
            "last_row": dict(self.last_row),
            "start_row": dict(self.start_row),
        }

    def load_state_dict(self, state_dict):
        for key, value in state_dict.items():
            setattr(self, key, value)

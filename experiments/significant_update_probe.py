"""A prototype, not part of rwdr: the controller's refit moves its mean only where the data says
so. ``python -m rwdr.train`` with the weighted-ML controller fit replaced by: the old
controller's means as the new features express them (weighted least squares), plus the weighted
regression of the exploration noise ``a - mu_old(x)`` on the new features restricted to the
directions (eigenvectors of the features' weighted covariance) whose coefficients differ from 0
at level ``SIGFIT_P`` (default 1e-3) under the episode-clustered Wald test of
``rwdr.reducers.significant_refit``; Sigma from the residuals of that mean (docs/method.md,
"Dimension rules", session 12: Swimmer-v5 with walks).

    .venv/bin/python experiments/significant_update_probe.py task=gym task.id=Swimmer-v5 \\
        +method=none task.episodes=10 iterations=50 eval.episodes=10 eval.every=5 \\
        task.distractors.dims=60 seed=0 trials=5 threads=1 log.progress=false \\
        log.tensorboard=false hydra.run.dir=outputs/significant_update/none
"""

from __future__ import annotations

import os
import sys

import torch

import rwdr.refit
from rwdr.linalg import with_constant_column
from rwdr.policies.head import LinearGaussianHead, weighted_ridge_least_squares
from rwdr.reducers.dims_rules import significant_directions
from rwdr.refit import episode_ids

LEVEL = float(os.environ.get("SIGFIT_P", "1e-3"))
_refit_controller = rwdr.refit.RefitStepper._refit_controller
_fit = LinearGaussianHead.fit
pending: dict = {}  # what the refit about to run needs: the old means and each step's episode


def refit_controller(self, result, phi, actions, returns, reduced=None, steps=None):
    old_features = self.reducer(phi) if reduced is None else reduced
    pending["old_means"] = self.head(old_features)[0].to(torch.float64)
    pending["episodes"] = None if steps is None else episode_ids(steps)
    try:
        return _refit_controller(self, result, phi, actions, returns, reduced, steps)
    finally:
        pending.clear()


def significant_update(x, noise, w, ridge, episodes):
    """(dk [a], dK [a, d], directions kept): the weighted LS of ``noise`` on ``x`` in the
    significant directions only (cluster-robust Wald test, one cluster per episode)."""
    fit = significant_directions(x, noise, w, ridge, LEVEL, episodes)
    dK = (fit.eigenvectors @ (fit.coefficients * fit.significant[:, None])).T
    return fit.y_mean - dK @ fit.x_mean, dK, int(fit.significant.sum())


def fit(self, features, actions, weights):
    report = _fit(self, features, actions, weights)
    if report.get("skipped") or pending.get("episodes") is None:
        return report  # contextual tasks, or a skipped fit: the plain refit
    x, a = features.to(torch.float64), actions.to(torch.float64)
    w = weights.to(torch.float64) / weights.to(torch.float64).sum()
    old_means = pending["old_means"]
    base = weighted_ridge_least_squares(with_constant_column(x), old_means, w, self.ridge)
    dk, dK, kept = significant_update(x, a - old_means, w, self.ridge, pending["episodes"])
    k, K = base[0] + dk, base[1:].T + dK
    residuals = a - k - x @ K.T
    correction = float((w.sum() ** 2 - (w**2).sum()) / w.sum())
    covariance = (w[:, None] * residuals).T @ residuals / correction
    self._replace_parameters(k, K, self._floored_scale_tril(covariance))
    print(f"significant update: {kept} of {x.shape[1]} directions", file=sys.stderr, flush=True)
    return report


if __name__ == "__main__":
    rwdr.refit.RefitStepper._refit_controller = refit_controller
    LinearGaussianHead.fit = fit
    from rwdr.train import cli

    sys.argv = ["rwdr.train", *sys.argv[1:]]
    cli()

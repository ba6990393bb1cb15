"""Trust-region refit (rwdr.trust_region): the KL of the controller that runs is bounded.

Oracles: ``controller_kl`` (the closed-form Gaussian KL, itself checked against
torch.distributions in test_policies.py) on the head the projection leaves, and the plain
weighted-ML refit it starts from.
"""

from __future__ import annotations

import pytest
import torch

from rwdr.policies import LinearGaussianHead, controller_kl
from rwdr.trust_region import TrustRegion, kl_path, project_controller, trust_region_refit

COVARIANCES = ["diag", "full"]


def random_head(generator, n_features, n_actions, covariance):
    head = LinearGaussianHead(n_features, n_actions, covariance=covariance)
    k = torch.randn(n_actions, generator=generator)
    K = torch.randn(n_actions, n_features, generator=generator) * 0.5
    root = torch.randn(n_actions, n_actions, generator=generator) * 0.3
    if covariance == "diag":
        sigma = torch.diag(0.2 + torch.rand(n_actions, generator=generator))
    else:
        sigma = root @ root.T + 0.2 * torch.eye(n_actions)
    head.set_parameters(k, K, sigma)
    return head


def refit_case(seed, covariance, n_samples=40, new_features=None):
    """An old controller and its plain refit on a small, far-off weighted batch."""
    generator = torch.Generator().manual_seed(seed)
    n, a = 3 + seed % 4, 2 + seed % 3
    old = random_head(generator, n, a, covariance)
    features = torch.randn(n_samples, n, generator=generator)
    # actions far from the old means and weights with a small effective sample size: a fit
    # that jumps (what the first tetherball refits and a fresh basis produce)
    actions = old(features)[0] + 3.0 + torch.randn(n_samples, a, generator=generator)
    weights = torch.rand(n_samples, generator=generator) ** 4
    new = old.snapshot()
    fitted = features if new_features is None else new_features(features, generator)
    assert not new.fit(fitted, actions, weights)["skipped"]
    return old, new, features, fitted


@pytest.mark.parametrize("covariance", COVARIANCES)
@pytest.mark.parametrize("seed", range(8))
def test_plain_refit_breaks_the_bound_and_the_trust_region_keeps_it(covariance, seed):
    bound = 0.5
    old, new, features, fitted = refit_case(seed, covariance)
    plain = float(controller_kl(new, fitted, old, features))
    assert plain > bound  # the defect: the plain refit is not a trust region
    step = trust_region_refit(new, fitted, old, features, bound)
    achieved = float(controller_kl(new, fitted, old, features))
    assert step.feasible and 0.0 < step.alpha < 1.0
    assert achieved <= bound + 1e-6
    assert achieved == pytest.approx(bound, rel=1e-5)  # the largest step: the bound is reached
    assert step.kl == achieved  # what it reports is the KL of the stored controller
    assert step.kl_fit == pytest.approx(plain, rel=1e-7)  # the path formula at alpha = 1


@pytest.mark.parametrize("covariance", COVARIANCES)
@pytest.mark.parametrize("seed", range(4))
def test_new_basis_that_spans_the_old_features_is_feasible(covariance, seed):
    """A rotated, wider basis expresses the old map exactly (projection start KL ~ 0)."""

    def rotate_and_widen(features, generator):
        n = features.shape[1]
        rotation = torch.linalg.qr(torch.randn(n, n, generator=generator))[0]
        extra = torch.randn(features.shape[0], 2, generator=generator)
        return torch.cat([features @ rotation + 0.3, extra], 1)

    old, new, features, fitted = refit_case(seed, covariance, new_features=rotate_and_widen)
    step = trust_region_refit(new, fitted, old, features, 0.3)
    assert step.kl_start < 1e-8
    assert float(controller_kl(new, fitted, old, features)) <= 0.3 + 1e-6


@pytest.mark.parametrize("covariance", COVARIANCES)
def test_fit_equal_to_the_old_controller_is_left_unchanged(covariance):
    old, _, features, _ = refit_case(0, covariance)
    new = old.snapshot()
    step = trust_region_refit(new, features, old, features, 0.1)
    assert step.alpha == 1.0 and step.kl == pytest.approx(0.0, abs=1e-12)
    for name in ("k", "K", "scale_tril"):
        torch.testing.assert_close(getattr(new, name), getattr(old, name), rtol=0, atol=0)


@pytest.mark.parametrize("covariance", COVARIANCES)
def test_full_fit_is_kept_when_the_bound_allows(covariance):
    old, new, features, fitted = refit_case(1, covariance)
    plain = {name: getattr(new, name).clone() for name in ("k", "K", "scale_tril")}
    kl = float(controller_kl(new, fitted, old, features))
    step = trust_region_refit(new, fitted, old, features, kl * 1.01)
    assert step.alpha == 1.0
    for name, value in plain.items():
        torch.testing.assert_close(getattr(new, name), value, rtol=0, atol=0)


@pytest.mark.parametrize("covariance", COVARIANCES)
def test_basis_that_lost_the_old_map_takes_the_closest_step(covariance):
    """Features that drop what the old controller reads: no step meets a tight bound."""
    old, new, features, fitted = refit_case(2, covariance, new_features=lambda f, g: f[:, :1])
    step = trust_region_refit(new, fitted, old, features, 1e-3)
    assert not step.feasible
    achieved = float(controller_kl(new, fitted, old, features))
    # the chosen step is the path's minimum, so no worse than either end (float32 storage aside)
    assert achieved <= min(step.kl_start, step.kl_fit) * (1 + 1e-6)


@pytest.mark.parametrize("covariance", COVARIANCES)
def test_entropy_bound(covariance):
    old, new, features, fitted = refit_case(3, covariance)
    drop = 0.05
    TrustRegion(bound=100.0, max_entropy_drop=drop).apply(new, fitted, old, features)
    assert 0.5 * (old.log_det_covariance - new.log_det_covariance) <= drop + 1e-9


def test_kl_path_matches_the_direct_kl_at_every_step():
    old, new, features, fitted = refit_case(4, "full")
    old_loc = old(features)[0].double()
    k_p, K_p = project_controller(old_loc, fitted, 1e-10)
    start_loc = k_p + fitted.double() @ K_p.T
    fit_loc = new(fitted)[0].double()
    old_tril = old.scale_tril.double()
    fit_cov = new.covariance_matrix.double()
    path = kl_path(old_loc, start_loc, fit_loc, old_tril, fit_cov)
    for alpha in (0.0, 0.3, 0.7, 1.0):
        probe = new.snapshot()
        probe.set_parameters(
            k_p + alpha * (new.k.double() - k_p),
            K_p + alpha * (new.K.double() - K_p),
            (1 - alpha) * old.covariance_matrix.double() + alpha * fit_cov,
        )
        direct = float(controller_kl(probe, fitted, old, features))
        assert path.kl(alpha) == pytest.approx(direct, rel=1e-5, abs=1e-9)


@pytest.mark.parametrize("covariance", COVARIANCES)
@pytest.mark.parametrize("seed", range(6))
def test_mean_first_split_keeps_the_bounds_and_moves_the_mean_first(covariance, seed):
    """``step_split="mean_first"``: the stored controller's KL (the closed-form oracle) is within
    the bound; the mean's step is the largest whose mean term fits (or 1); Sigma's the largest
    within what is left; and the entropy bound holds."""
    bound, drop = 0.5, 0.02
    old, new, features, fitted = refit_case(seed, covariance)
    joint = new.snapshot()
    step = trust_region_refit(new, fitted, old, features, bound, drop, step_split="mean_first")
    achieved = float(controller_kl(new, fitted, old, features))
    assert step.feasible and achieved <= bound + 1e-6 and step.kl == achieved
    assert 0.5 * (old.log_det_covariance - new.log_det_covariance) <= drop + 1e-6
    path = _path(old, joint, features, fitted)  # the path in float64, from the stored fit
    mean_step, covariance_step = step.alpha, step.alpha_covariance
    assert path.mean_kl(mean_step) <= bound * (1 + 1e-6)
    assert mean_step == 1.0 or path.mean_kl(min(1.0, mean_step + 1e-4)) > bound * (1 - 1e-4)
    # Sigma stops only at its end, at the entropy bound, or where the KL reaches the bound
    entropy_binds = -0.5 * path.log_det_change(min(1.0, covariance_step + 1e-4)) > drop
    assert covariance_step == 1.0 or entropy_binds or achieved >= bound * (1 - 1e-4)
    # never shorter than the joint step for the mean
    assert trust_region_refit(joint, fitted, old, features, bound, drop).alpha <= mean_step + 1e-9


@pytest.mark.parametrize("covariance", COVARIANCES)
@pytest.mark.parametrize("seed", range(4))
def test_mean_first_frees_the_mean_from_a_binding_entropy_bound(covariance, seed):
    """A refit whose Sigma shrinks far (tetherball_hard's late refits): with one joint step the
    entropy bound holds the mean near the old one; split, the mean takes its whole step."""
    generator = torch.Generator().manual_seed(100 + seed)
    n, a = 3 + seed % 3, 2 + seed % 2
    old = random_head(generator, n, a, covariance)
    features = torch.randn(200, n, generator=generator)
    actions = old(features)[0] + 0.3 + 0.05 * torch.randn(200, a, generator=generator)
    fit = old.snapshot()
    assert not fit.fit(features, actions, torch.ones(200))["skipped"]
    bound, drop = 1.0, 0.05
    joint, split = fit.snapshot(), fit.snapshot()
    joint_step = trust_region_refit(joint, features, old, features, bound, drop)
    split_step = trust_region_refit(
        split, features, old, features, bound, drop, step_split="mean_first"
    )
    assert joint_step.alpha < 0.1  # the defect: the entropy bound stops the joint step early
    assert split_step.alpha == 1.0  # the mean's whole step fits the KL bound
    torch.testing.assert_close(split.k, fit.k, rtol=0, atol=0)
    for head in (joint, split):
        assert 0.5 * (old.log_det_covariance - head.log_det_covariance) <= drop + 1e-6
        assert float(controller_kl(head, features, old, features)) <= bound + 1e-6


def test_mean_first_without_bounds_that_bind_is_the_plain_refit():
    old, new, features, fitted = refit_case(1, "full")
    plain = {name: getattr(new, name).clone() for name in ("k", "K", "scale_tril")}
    kl = float(controller_kl(new, fitted, old, features))
    step = trust_region_refit(new, fitted, old, features, kl * 1.01, step_split="mean_first")
    assert step.alpha == 1.0 and step.alpha_covariance == 1.0
    for name, value in plain.items():
        torch.testing.assert_close(getattr(new, name), value, rtol=0, atol=0)


def test_unknown_step_split_is_refused():
    old, new, features, fitted = refit_case(0, "diag")
    with pytest.raises(ValueError, match="step_split"):
        trust_region_refit(new, fitted, old, features, 0.5, step_split="mean")


def _path(old, fit, features, fitted):
    old_loc = old(features)[0].double()
    k_p, K_p = project_controller(old_loc, fitted, 1e-10)
    start_loc = k_p + fitted.double() @ K_p.T
    return kl_path(
        old_loc,
        start_loc,
        fit(fitted)[0].double(),
        old.scale_tril.double(),
        fit.covariance_matrix.double(),
    )

"""Tests of rwdr.policies: oracles computed independently of the implementation."""

from __future__ import annotations

import io
import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torch.distributions import Independent, MultivariateNormal, Normal, kl_divergence
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rwdr.policies import LinearGaussianHead, controller_kl, gaussian_kl, make_policy

COVARIANCES = ["diag", "full"]


# ------------------------------------------------------------------------------------ helpers
class FixedProjection(nn.Module):
    """Stand-in reducer: phi~(x) = x @ P with P a buffer (its width is the reduced dimension)."""

    def __init__(self, projection: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("projection", projection)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return observation @ self.projection


class RandomWalkEnv(EnvBase):
    """Minimal batched env: observation random walk, fixed horizon, actions clipped to [-1, 1]."""

    def __init__(self, n_envs: int = 4, obs_dim: int = 6, act_dim: int = 2, horizon: int = 5):
        super().__init__(batch_size=torch.Size([n_envs]))
        shape = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*shape, obs_dim)), shape=shape
        )
        self.action_spec = Bounded(low=-1.0, high=1.0, shape=(*shape, act_dim))
        self.reward_spec = Unbounded(shape=(*shape, 1))
        self.horizon = horizon
        self._x = torch.zeros(*shape, obs_dim)
        self._t = torch.zeros(*shape, 1, dtype=torch.int64)

    def _set_seed(self, seed):
        self.rng = torch.Generator().manual_seed(0 if seed is None else seed)

    def _reset(self, tensordict, **kwargs):
        mask = torch.ones(self.batch_size, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").view(self.batch_size)
        self._x = torch.where(mask[:, None], torch.randn(self._x.shape), self._x)
        self._t = torch.where(mask[:, None], 0, self._t)
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            observation=self._x.clone(),
            done=done,
            terminated=done.clone(),
            batch_size=self.batch_size,
        )

    def _step(self, tensordict):
        action = tensordict["action"].clamp(-1.0, 1.0)
        self._x = self._x + 0.1 * torch.randn(self._x.shape)
        self._t = self._t + 1
        done = self._t >= self.horizon
        return TensorDict(
            observation=self._x.clone(),
            reward=-action.pow(2).sum(-1, keepdim=True),
            done=done,
            terminated=done.clone(),
            batch_size=self.batch_size,
        )


def random_scale_tril(n: int, generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    a = torch.randn(n, n, generator=generator, dtype=dtype)
    return torch.linalg.cholesky(a @ a.T + 0.5 * torch.eye(n, dtype=dtype))


def linear_gaussian_data(n_samples, n_features, n_actions, seed, covariance="full"):
    """Samples of u = k + K phi + L eps with known (k, K, Sigma = L L^T)."""
    g = torch.Generator().manual_seed(seed)
    k = torch.randn(n_actions, generator=g, dtype=torch.float64)
    K = torch.randn(n_actions, n_features, generator=g, dtype=torch.float64)
    if covariance == "diag":
        L = torch.diag(0.2 + torch.rand(n_actions, generator=g, dtype=torch.float64))
    else:
        L = 0.5 * random_scale_tril(n_actions, g)
    phi = 1.5 + torch.randn(n_samples, n_features, generator=g, dtype=torch.float64)
    noise = torch.randn(n_samples, n_actions, generator=g, dtype=torch.float64)
    u = k + phi @ K.T + noise @ L.T
    return phi, u, (k, K, L @ L.T)


def numpy_weighted_ml(phi, u, d, ridge=0.0):
    """Independent oracle: weighted (ridge) least squares + the Z-corrected covariance
    (docs/method.md, "Controller")."""
    phi, u, d = (np.asarray(t, dtype=np.float64) for t in (phi, u, d))
    w = d / d.sum()
    X = np.hstack([np.ones((len(phi), 1)), phi])
    G = X.T @ np.diag(w) @ X
    penalty = np.eye(X.shape[1])
    penalty[0, 0] = 0.0  # bias not regularised
    lam = ridge * np.trace(G) / X.shape[1]
    theta = np.linalg.solve(G + lam * penalty, X.T @ np.diag(w) @ u)
    R = u - X @ theta
    Z = (w.sum() ** 2 - (w**2).sum()) / w.sum()
    sigma = R.T @ np.diag(w) @ R / Z
    return theta[0], theta[1:].T, sigma, Z


def state_of(head: LinearGaussianHead) -> dict[str, torch.Tensor]:
    return {name: t.clone() for name, t in head.state_dict().items()}


def assert_same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for name in a:
        assert torch.equal(a[name], b[name]), name


# -------------------------------------------------------------------------------- init/forward
@pytest.mark.parametrize("covariance", COVARIANCES)
def test_init_is_zero_mean_with_init_std_identity_covariance(covariance):
    head = LinearGaussianHead(4, 3, covariance=covariance, init_std=0.7)
    assert list(dict(head.named_parameters())) == []
    assert set(dict(head.named_buffers())) == {"k", "K", "scale_tril"}
    loc, scale = head(torch.randn(10, 4))
    assert torch.equal(loc, torch.zeros(10, 3))
    expected_cov = 0.49 * torch.eye(3)
    torch.testing.assert_close(head.covariance_matrix, expected_cov)
    if covariance == "diag":
        assert scale.shape == (10, 3)
        torch.testing.assert_close(scale, torch.full((10, 3), 0.7))
    else:
        assert scale.shape == (10, 3, 3)
        torch.testing.assert_close(scale, 0.7 * torch.eye(3).expand(10, 3, 3))


def test_forward_outputs_do_not_alias_buffers():
    head = LinearGaussianHead(2, 2)
    _, scale = head(torch.zeros(2))
    scale.add_(5.0)
    assert torch.equal(head.scale_tril, torch.eye(2))


def test_forward_rejects_wrong_feature_width():
    with pytest.raises(ValueError, match="3 columns"):
        LinearGaussianHead(3, 1)(torch.zeros(4, 2))


# ------------------------------------------------------------------------------------------ fit
@pytest.mark.parametrize("covariance", COVARIANCES)
def test_fit_recovers_known_linear_gaussian_parameters(covariance):
    phi, u, (k, K, sigma) = linear_gaussian_data(40_000, 3, 2, seed=1, covariance=covariance)
    weights = torch.rand(len(phi), generator=torch.Generator().manual_seed(2)) + 0.1
    head = LinearGaussianHead(7, 2, covariance=covariance)
    info = head.fit(phi, u, weights)
    assert info["skipped"] is False and head.n_features == 3
    torch.testing.assert_close(head.k.double(), k, atol=0.03, rtol=0)
    torch.testing.assert_close(head.K.double(), K, atol=0.02, rtol=0)
    fitted = head.covariance_matrix.double()
    if covariance == "diag":
        torch.testing.assert_close(fitted, torch.diag(sigma.diagonal()), atol=0.01, rtol=0)
    else:
        torch.testing.assert_close(fitted, sigma, atol=0.01, rtol=0)


@pytest.mark.parametrize("covariance", COVARIANCES)
def test_fit_equals_numpy_weighted_least_squares_with_z_correction(covariance):
    phi, u, _ = linear_gaussian_data(60, 4, 3, seed=3)
    d = torch.from_numpy(np.random.default_rng(4).exponential(size=60))
    k, K, sigma, Z = numpy_weighted_ml(phi, u, d)
    head = LinearGaussianHead(4, 3, covariance=covariance, ridge=0.0)
    info = head.fit(phi, u, d)
    assert info["skipped"] is False
    assert info["bias_correction"] == pytest.approx(Z, rel=1e-12)
    w = d / d.sum()
    assert info["effective_sample_size"] == pytest.approx(float(1 / (w**2).sum()), rel=1e-12)
    np.testing.assert_allclose(head.k.numpy(), k, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(head.K.numpy(), K, atol=1e-6, rtol=1e-6)
    expected = np.diag(np.diag(sigma)) if covariance == "diag" else sigma
    np.testing.assert_allclose(head.covariance_matrix.numpy(), expected, atol=1e-6, rtol=1e-6)


def test_fit_default_ridge_is_negligible_on_well_posed_data():
    phi, u, _ = linear_gaussian_data(60, 4, 2, seed=5)
    d = torch.rand(60, generator=torch.Generator().manual_seed(6))
    k, K, _, _ = numpy_weighted_ml(phi, u, d)
    head = LinearGaussianHead(4, 2)  # ridge=1e-8
    head.fit(phi, u, d)
    np.testing.assert_allclose(head.k.numpy(), k, atol=1e-5)
    np.testing.assert_allclose(head.K.numpy(), K, atol=1e-5)


def test_fit_ridge_is_relative_to_the_gram_trace_and_spares_the_bias():
    phi, u, _ = linear_gaussian_data(80, 3, 2, seed=7)
    d = torch.rand(80, generator=torch.Generator().manual_seed(8)) + 0.5
    k, K, sigma, _ = numpy_weighted_ml(phi, u, d, ridge=0.3)
    head = LinearGaussianHead(3, 2, covariance="full", ridge=0.3)
    head.fit(phi, u, d)
    np.testing.assert_allclose(head.k.numpy(), k, atol=1e-6)
    np.testing.assert_allclose(head.K.numpy(), K, atol=1e-6)
    np.testing.assert_allclose(head.covariance_matrix.numpy(), sigma, atol=1e-5, rtol=1e-6)
    # an overwhelming ridge kills K, and the unpenalised bias becomes the weighted mean action
    head = LinearGaussianHead(3, 2, ridge=1e12)
    head.fit(phi, u, d)
    assert head.K.abs().max() < 1e-6
    torch.testing.assert_close(
        head.k.double(), (d[:, None] * u).sum(0) / d.sum(), atol=1e-5, rtol=0
    )


def test_default_ridge_solves_collinear_features():
    g = torch.Generator().manual_seed(13)
    column = torch.randn(200, 1, generator=g, dtype=torch.float64)
    phi = torch.cat([column, column], dim=1)  # X^T W X is singular without the ridge
    u = 1.0 + 4.0 * column + 0.1 * torch.randn(200, 1, generator=g, dtype=torch.float64)
    head = LinearGaussianHead(2, 1)
    assert head.fit(phi, u, torch.ones(200))["skipped"] is False
    torch.testing.assert_close(
        head.K.double(), torch.tensor([[2.0, 2.0]]).double(), atol=0.05, rtol=0
    )
    torch.testing.assert_close(head.k.double(), torch.tensor([1.0]).double(), atol=0.05, rtol=0)


@pytest.mark.parametrize("covariance", COVARIANCES)
def test_integer_weights_equal_repeated_samples(covariance):
    phi, u, _ = linear_gaussian_data(30, 3, 2, seed=9)
    counts = torch.from_numpy(np.random.default_rng(10).integers(1, 4, size=30)).double()
    weighted = LinearGaussianHead(3, 2, covariance=covariance)
    info_weighted = weighted.fit(phi, u, counts)
    repeats = counts.long()
    repeated = LinearGaussianHead(3, 2, covariance=covariance)
    info_repeated = repeated.fit(
        phi.repeat_interleave(repeats, 0),
        u.repeat_interleave(repeats, 0),
        torch.ones(int(repeats.sum()), dtype=torch.float64),
    )
    torch.testing.assert_close(weighted.k, repeated.k, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(weighted.K, repeated.K, atol=1e-6, rtol=1e-6)
    # the ML numerators agree; the Z of docs/method.md differs: 1 - sum c^2 / C^2 against 1 - 1 / C
    total = counts.sum()
    z_weighted = float(1 - (counts**2).sum() / total**2)
    z_repeated = float(1 - 1 / total)
    assert info_weighted["bias_correction"] == pytest.approx(z_weighted, rel=1e-12)
    assert info_repeated["bias_correction"] == pytest.approx(z_repeated, rel=1e-12)
    torch.testing.assert_close(
        weighted.covariance_matrix.double() * z_weighted,
        repeated.covariance_matrix.double() * z_repeated,
        atol=1e-6,
        rtol=1e-5,
    )


def test_fit_does_not_clip_actions():
    phi = torch.randn(50, 2)
    head = LinearGaussianHead(2, 1)
    head.fit(phi, 100.0 + torch.zeros(50, 1), torch.ones(50))
    torch.testing.assert_close(head.k, torch.tensor([100.0]))


@pytest.mark.parametrize("covariance", COVARIANCES)
def test_std_floor_keeps_sigma_positive_definite(covariance):
    phi = torch.randn(40, 3, dtype=torch.float64)
    u = phi @ torch.tensor([[1.0, -2.0, 0.5], [0.3, 0.0, 1.0]], dtype=torch.float64).T
    head = LinearGaussianHead(3, 2, covariance=covariance, min_std=1e-3)
    assert head.fit(phi, u, torch.ones(40))["skipped"] is False
    eigenvalues = torch.linalg.eigvalsh(head.covariance_matrix.double())
    torch.testing.assert_close(eigenvalues, torch.full((2,), 1e-6, dtype=torch.float64))


def test_fit_replaces_buffers_when_the_feature_dimension_changes():
    head = LinearGaussianHead(5, 2)
    phi5, u, _ = linear_gaussian_data(100, 5, 2, seed=11)
    assert head.fit(phi5, u, torch.ones(100))["n_features"] == 5
    phi3, u, _ = linear_gaussian_data(100, 3, 2, seed=12)
    assert head.fit(phi3, u, torch.ones(100))["n_features"] == 3
    assert head.K.shape == (2, 3) and head.K.dtype == torch.float32
    loc, scale = head(phi3.float())
    assert loc.shape == (100, 2) and scale.shape == (100, 2)
    with pytest.raises(ValueError):
        head(phi5.float())


@pytest.mark.parametrize(
    ("weights", "reason"),
    [
        (torch.tensor([1.0, float("nan"), 1.0, 1.0]), "non-finite weights"),
        (torch.tensor([1.0, float("inf"), 1.0, 1.0]), "non-finite weights"),
        (torch.zeros(4), "weights sum to zero"),
        (torch.tensor([1.0, -1.0, 1.0, 1.0]), "negative weights"),
        (torch.tensor([0.0, 1.0, 0.0, 0.0]), "all weight on one sample (Z = 0)"),
    ],
)
def test_invalid_weights_skip_and_leave_the_controller_unchanged(weights, reason):
    head = LinearGaussianHead(2, 2, covariance="full")
    head.fit(torch.randn(30, 2), torch.randn(30, 2), torch.ones(30))
    before = state_of(head)
    info = head.fit(torch.randn(4, 3), torch.randn(4, 2), weights)
    assert info == {"skipped": True, "reason": reason}
    assert_same_state(before, state_of(head))


def test_non_finite_solution_skips_and_leaves_the_controller_unchanged():
    head = LinearGaussianHead(2, 1)
    before = state_of(head)
    features = torch.randn(10, 2)
    features[3, 1] = float("inf")
    info = head.fit(features, torch.randn(10, 1), torch.ones(10))
    assert info["skipped"] is True and info["reason"] == "non-finite solution"
    assert_same_state(before, state_of(head))


def test_fit_rejects_inconsistent_shapes():
    head = LinearGaussianHead(2, 2)
    with pytest.raises(ValueError):
        head.fit(torch.randn(10, 2), torch.randn(10, 3), torch.ones(10))
    with pytest.raises(ValueError):
        head.fit(torch.randn(10, 2), torch.randn(9, 2), torch.ones(10))


def test_snapshot_is_independent_of_later_fits():
    head = LinearGaussianHead(2, 1)
    old = head.snapshot()
    head.fit(torch.randn(50, 4), torch.randn(50, 1) + 3, torch.ones(50))
    assert old.n_features == 2 and torch.equal(old.k, torch.zeros(1))
    assert head.n_features == 4


# ------------------------------------------------------------------------------------------- KL
def random_gaussians(batch, n, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    loc = torch.randn(batch, n, generator=g, dtype=dtype)
    std = 0.3 + torch.rand(batch, n, generator=g, dtype=dtype)
    tril = torch.stack([random_scale_tril(n, g, dtype) for _ in range(batch)])
    return loc, std, tril


def test_gaussian_kl_diag_matches_torch_distributions():
    loc_p, std_p, _ = random_gaussians(16, 3, seed=0)
    loc_q, std_q, _ = random_gaussians(16, 3, seed=1)
    expected = kl_divergence(
        Independent(Normal(loc_p, std_p), 1), Independent(Normal(loc_q, std_q), 1)
    ).mean()
    torch.testing.assert_close(gaussian_kl(loc_p, std_p, loc_q, std_q), expected)


def test_gaussian_kl_full_matches_torch_distributions():
    loc_p, _, tril_p = random_gaussians(16, 3, seed=2)
    loc_q, _, tril_q = random_gaussians(16, 3, seed=3)
    expected = kl_divergence(
        MultivariateNormal(loc_p, scale_tril=tril_p), MultivariateNormal(loc_q, scale_tril=tril_q)
    ).mean()
    torch.testing.assert_close(gaussian_kl(loc_p, tril_p, loc_q, tril_q), expected)


def test_gaussian_kl_mixed_diag_and_full_matches_torch_distributions():
    loc_p, std_p, _ = random_gaussians(8, 2, seed=4)
    loc_q, _, tril_q = random_gaussians(8, 2, seed=5)
    p = MultivariateNormal(loc_p, scale_tril=torch.diag_embed(std_p))
    q = MultivariateNormal(loc_q, scale_tril=tril_q)
    torch.testing.assert_close(gaussian_kl(loc_p, std_p, loc_q, tril_q), kl_divergence(p, q).mean())
    torch.testing.assert_close(gaussian_kl(loc_q, tril_q, loc_p, std_p), kl_divergence(q, p).mean())


@pytest.mark.parametrize("covariance", COVARIANCES)
def test_gaussian_kl_is_zero_for_identical_gaussians(covariance):
    loc, std, tril = random_gaussians(8, 3, seed=6)
    scale = std if covariance == "diag" else tril
    assert gaussian_kl(loc, scale, loc, scale).abs() < 1e-12


def fitted_head(n_features, covariance, seed):
    phi, u, _ = linear_gaussian_data(200, n_features, 2, seed=seed)
    head = LinearGaussianHead(n_features, 2, covariance=covariance)
    head.fit(phi, u, torch.rand(200, generator=torch.Generator().manual_seed(seed)))
    return head


@pytest.mark.parametrize("covariance", COVARIANCES)
def test_controller_kl_with_different_feature_dimensions(covariance):
    new, old = fitted_head(4, covariance, seed=20), fitted_head(2, covariance, seed=21)
    states = torch.randn(50, 6)
    new_features, old_features = states[:, :4], states[:, 4:]
    loc_new, scale_new = new(new_features)
    loc_old, scale_old = old(old_features)
    if covariance == "diag":
        p = Independent(Normal(loc_new.double(), scale_new.double()), 1)
        q = Independent(Normal(loc_old.double(), scale_old.double()), 1)
    else:
        p = MultivariateNormal(loc_new.double(), scale_tril=scale_new.double())
        q = MultivariateNormal(loc_old.double(), scale_tril=scale_old.double())
    expected = kl_divergence(p, q).mean()
    torch.testing.assert_close(controller_kl(new, new_features, old, old_features), expected)


def test_controller_kl_is_zero_for_the_same_controller_on_richer_features():
    old = fitted_head(2, "full", seed=22)
    new = LinearGaussianHead(3, 2, covariance="full")
    new.k, new.scale_tril = old.k.clone(), old.scale_tril.clone()
    new.K = torch.cat([old.K, torch.zeros(2, 1)], dim=1)  # ignores the extra feature
    old_features = torch.randn(40, 2)
    new_features = torch.cat([old_features, torch.randn(40, 1)], dim=1)
    assert controller_kl(new, new_features, old, old_features).abs() < 1e-10
    assert controller_kl(old, old_features, old.snapshot(), old_features).abs() < 1e-12


# --------------------------------------------------------------------------------------- policy
def head_with_known_parameters(covariance):
    head = LinearGaussianHead(2, 2, covariance=covariance)
    head.k = torch.tensor([0.5, -1.0])
    head.K = torch.tensor([[1.0, 0.0], [2.0, -1.0]])
    if covariance == "diag":
        head.scale_tril = torch.diag(torch.tensor([0.3, 2.0]))
    else:
        head.scale_tril = torch.tensor([[0.5, 0.0], [0.8, 0.4]])
    return head


@pytest.mark.parametrize("shape", [(7, 2), (3, 5, 4), (1,)])
def test_diagonal_log_prob_is_the_distributions_float_for_float(shape):
    """The collected steps' log-prob, computed without building the distribution, is
    torchrl's IndependentNormal's to the last bit (the runs' numbers do not move), and a
    non-finite mean gives a non-finite log-prob instead of the distribution's argument error."""
    from torchrl.modules import IndependentNormal

    from rwdr.policies.policy import diagonal_normal_log_prob

    generator = torch.Generator().manual_seed(3)
    loc = torch.randn(shape, generator=generator) * 4
    scale = torch.rand(shape, generator=generator) * 2 + 1e-3
    value = loc + torch.randn(shape, generator=generator) * scale * 3
    ours = diagonal_normal_log_prob(value, loc, scale)
    assert torch.equal(ours, IndependentNormal(loc, scale).log_prob(value))
    loc[..., 0] = float("nan")
    assert torch.isnan(diagonal_normal_log_prob(value, loc, scale)).all()


@pytest.mark.parametrize("covariance", COVARIANCES)
def test_policy_random_samples_have_the_controller_mean_and_covariance(covariance):
    torch.manual_seed(0)
    head = head_with_known_parameters(covariance)
    policy = make_policy(nn.Identity(), head)
    n_samples = 40_000
    observation = torch.tensor([1.0, 3.0]).expand(n_samples, 2)
    td = policy(TensorDict(observation=observation, batch_size=[n_samples]))
    mean = torch.tensor([1.5, -2.0])  # k + K x
    sigma = head.covariance_matrix
    assert set(td.keys()) == {"observation", "loc", head.scale_key, "action", "action_log_prob"}
    torch.testing.assert_close(td["loc"], mean.expand(n_samples, 2))
    actions = td["action"].double()
    standard_error = sigma.diagonal().sqrt().double() / n_samples**0.5
    assert ((actions.mean(0) - mean.double()).abs() < 5 * standard_error).all()
    empirical = torch.cov(actions.T)
    torch.testing.assert_close(empirical, sigma.double(), atol=0.03 * sigma.max().item(), rtol=0)
    # the stored log-prob is the controller's density of the stored action
    reference = MultivariateNormal(mean, scale_tril=head.scale_tril)
    torch.testing.assert_close(td["action_log_prob"], reference.log_prob(td["action"]))


@pytest.mark.parametrize("covariance", COVARIANCES)
def test_policy_deterministic_action_is_the_mean(covariance):
    head = head_with_known_parameters(covariance)
    reducer = FixedProjection(torch.randn(5, 2))
    policy = make_policy(reducer, head)
    observation = torch.randn(32, 5)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = policy(TensorDict(observation=observation, batch_size=[32]))
    expected_loc, _ = head(reducer(observation))
    assert torch.equal(td["action"], td["loc"])
    torch.testing.assert_close(td["loc"], expected_loc)
    assert "features" not in td.keys()


def test_policy_does_not_clip_actions():
    head = LinearGaussianHead(1, 1, init_std=1e-3)
    head.k = torch.tensor([50.0])
    td = make_policy(nn.Identity(), head)(TensorDict(observation=torch.zeros(8, 1), batch_size=[8]))
    assert (td["action"] > 49).all()


@pytest.mark.parametrize("covariance", COVARIANCES)
def test_collector_follows_reducer_and_head_dimension_changes_without_copies(covariance):
    torch.manual_seed(0)
    obs_dim, act_dim = 6, 2
    reducer = FixedProjection(torch.randn(obs_dim, 5))
    head = LinearGaussianHead(5, act_dim, covariance=covariance)
    policy = make_policy(reducer, head)
    collector = Collector(
        RandomWalkEnv(n_envs=4, obs_dim=obs_dim, act_dim=act_dim, horizon=5),
        policy,
        frames_per_batch=40,
        total_frames=-1,
        auto_register_policy_transforms=False,
    )
    assert collector.policy is policy
    expected_keys = {"loc", head.scale_key, "action", "action_log_prob"}
    widths = iter([3, 7, 2])
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for batch_index, data in enumerate(collector):
                assert data.shape == (4, 10)
                assert expected_keys <= set(data.keys()) and "features" not in data.keys()
                # the batch was produced by the *current* reducer and head
                loc, scale = head(reducer(data["observation"]))
                torch.testing.assert_close(data["loc"], loc)
                torch.testing.assert_close(data[head.scale_key], scale)
                assert not torch.equal(data["action"], data["loc"])  # RANDOM: samples
                width = next(widths, None)
                if width is None:
                    break
                reducer.projection = torch.randn(obs_dim, width)
                features = reducer(data["observation"].reshape(-1, obs_dim))
                actions = torch.randn(len(features), act_dim) + batch_index + 1.0
                assert head.fit(features, actions, torch.rand(len(features)))["skipped"] is False
                assert head.n_features == width
                collector.update_policy_weights_()  # a no-op here that must not fail
        assert batch_index == 3
        resized = [w for w in caught if "resized" in str(w.message)]
        assert resized == []
    finally:
        collector.shutdown()


# ---------------------------------------------------------------------------- state and device
@pytest.mark.parametrize("covariance", COVARIANCES)
def test_state_dict_round_trip_with_a_different_feature_dimension(covariance):
    source = fitted_head(5, covariance, seed=30)
    target = LinearGaussianHead(2, 2, covariance=covariance)
    buffer = io.BytesIO()
    torch.save(source.state_dict(), buffer)
    buffer.seek(0)
    target.load_state_dict(torch.load(buffer))
    assert target.n_features == 5
    features = torch.randn(9, 5)
    for got, want in zip(target(features), source(features), strict=True):
        torch.testing.assert_close(got, want, rtol=0, atol=0)


def test_policy_state_dict_round_trip_resizes_the_nested_head():
    source = make_policy(nn.Identity(), fitted_head(4, "diag", seed=31))
    target_head = LinearGaussianHead(1, 2)
    target = make_policy(nn.Identity(), target_head)
    target.load_state_dict(source.state_dict())
    assert target_head.n_features == 4
    observation = torch.randn(6, 4)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        got = target(TensorDict(observation=observation, batch_size=[6]))
        want = source(TensorDict(observation=observation, batch_size=[6]))
    assert torch.equal(got["action"], want["action"])


def test_diag_head_refuses_a_full_scale_tril():
    full = fitted_head(3, "full", seed=32)
    with pytest.raises(RuntimeError, match="not diagonal"):
        LinearGaussianHead(3, 2, covariance="diag").load_state_dict(full.state_dict())


def test_to_dtype_is_kept_by_fit():
    head = LinearGaussianHead(2, 2).to(torch.float64)
    head.fit(torch.randn(20, 3), torch.randn(20, 2), torch.ones(20))
    assert all(t.dtype == torch.float64 for t in head.buffers())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_policy_and_fit_stay_on_the_device():
    device = torch.device("cuda")
    head = LinearGaussianHead(3, 2, covariance="full").to(device)
    reducer = FixedProjection(torch.randn(4, 3)).to(device)
    info = head.fit(
        torch.randn(50, 5, device=device),
        torch.randn(50, 2, device=device),
        torch.ones(50, device=device),
    )
    assert info["skipped"] is False and head.K.device.type == "cuda"
    reducer.projection = torch.randn(4, 5, device=device)
    td = make_policy(reducer, head)(
        TensorDict(observation=torch.randn(7, 4, device=device), batch_size=[7], device=device)
    )
    assert td["action"].device.type == "cuda"
    assert (
        controller_kl(
            head, torch.randn(7, 5, device=device), head, torch.randn(7, 5, device=device)
        )
        >= 0
    )


# ------------------------------------------------------------- the composed mean (affine reducers)
AFFINE_REDUCERS = ["none", "pca", "rwpca", "pre_pca", "cmi"]


def oracle_loc(reducer, head, observation):
    """k + K phi~(x), the reducer and the head in turn, all in float64."""
    return head.k.double() + reducer(observation.double()).double() @ head.K.double().T


def fitted_reducer(name: str, phi: torch.Tensor, weights: torch.Tensor):
    from rwdr.reducers import make_reducer

    reducer = make_reducer(name, phi.shape[1], strict=False, k=4, explained_variance=0.95)
    return reducer.fit(phi, weights, returns=weights)


@pytest.mark.parametrize("name", AFFINE_REDUCERS)
def test_policy_mean_through_the_composed_map_equals_reducer_then_head(name):
    torch.manual_seed(0)
    phi = torch.randn(300, 3) @ torch.randn(3, 12) + 0.3 * torch.randn(300, 12)
    weights = torch.rand(300, dtype=torch.float64)
    reducer = fitted_reducer(name, phi, weights)
    assert reducer.affine_map() is not None
    head = LinearGaussianHead(reducer.n_components, 2)
    head.K.normal_()
    head.k.normal_()
    policy = make_policy(reducer, head)
    observation = torch.randn(40, 12)
    td = policy(TensorDict(observation=observation, batch_size=[40]))
    expected = oracle_loc(reducer, head, observation)
    torch.testing.assert_close(td["loc"].double(), expected, rtol=1e-5, atol=1e-5)
    assert policy._mean_map_cache[2] is not None  # it did take the composed path


def test_policy_composed_map_follows_every_change_of_reducer_and_head():
    torch.manual_seed(1)
    phi = torch.randn(200, 8)
    reducer = make_reducer_rwpca(phi)
    head = LinearGaussianHead(reducer.n_components, 2)
    policy = make_policy(reducer, head)
    observation = torch.randn(10, 8)

    def assert_current():
        td = policy(TensorDict(observation=observation, batch_size=[10]))
        expected = oracle_loc(reducer, head, observation)
        torch.testing.assert_close(td["loc"].double(), expected, rtol=1e-5, atol=1e-5)

    assert_current()
    head.K.add_(1.0)  # in place
    assert_current()
    head.fit(reducer(phi), torch.randn(200, 2), torch.rand(200))  # buffers replaced
    assert_current()
    reducer.fit(phi[:50] * 3, torch.rand(50))  # new components, maybe a new width
    head.fit(reducer(phi), torch.randn(200, 2), torch.rand(200))
    assert_current()
    reducer.load_state_dict(make_reducer_rwpca(torch.randn(200, 8)).state_dict())
    head.fit(reducer(phi), torch.randn(200, 2), torch.rand(200))
    assert_current()


def make_reducer_rwpca(phi):
    from rwdr.reducers import ReturnWeightedPCA

    return ReturnWeightedPCA(phi.shape[1], explained_variance=0.9).fit(phi, torch.rand(len(phi)))


def test_policy_with_a_non_affine_reducer_takes_the_modules_in_turn():
    from rwdr.reducers import make_reducer

    torch.manual_seed(2)
    phi = torch.randn(100, 5)
    reducer = make_reducer("kpca", 5, landmarks=20).fit(phi, torch.rand(100))
    assert reducer.affine_map() is None
    head = LinearGaussianHead(reducer.n_components, 2)
    head.K.normal_()
    td = make_policy(reducer, head)(TensorDict(observation=phi[:7], batch_size=[7]))
    assert torch.equal(td["loc"], head(reducer(phi[:7]))[0])


def test_policy_composed_path_keeps_the_wrong_width_error():
    reducer = make_reducer_rwpca(torch.randn(50, 6))
    policy = make_policy(reducer, LinearGaussianHead(reducer.n_components, 2))
    with pytest.raises(ValueError, match="n_features=6"):
        policy(TensorDict(observation=torch.randn(3, 7), batch_size=[3]))


def test_policy_diagonal_draw_is_the_normal_distributions_draw():
    head = head_with_known_parameters("diag")
    policy = make_policy(nn.Identity(), head, return_log_prob=False)
    observation = torch.randn(64, 2)
    torch.manual_seed(5)
    action = policy(TensorDict(observation=observation, batch_size=[64]))["action"]
    loc, scale = head(observation)
    torch.manual_seed(5)
    assert torch.equal(action, Independent(Normal(loc, scale), 1).rsample())

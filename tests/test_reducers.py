"""Reducers against independent oracles: scikit-learn's PCA, numpy eigendecompositions, planted
structure, a brute-force CMIM and sklearn's mutual information."""

import math
import time

import numpy as np
import pytest
import scipy.linalg
import torch
from sklearn.decomposition import PCA as SklearnPCA
from sklearn.metrics import mutual_info_score

from rwdr import reducers
from rwdr.reducers import (
    PCA,
    CMISelector,
    Identity,
    KernelRWPCA,
    PrePCA,
    ReturnWeightedPCA,
    make_reducer,
)

# ----------------------------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------------------------


def decaying_spectrum_data(n_samples=400, n_features=15, seed=0):
    """Full-rank data with standard deviations from 10 down to 0.1 along a random rotation."""
    rng = np.random.default_rng(seed)
    scales = np.logspace(1, -1, n_features)
    rotation, _ = np.linalg.qr(rng.standard_normal((n_features, n_features)))
    return (rng.standard_normal((n_samples, n_features)) * scales) @ rotation.T + 3.0


def planted_signal(n_samples=1000, latent=3, n_features=50, noise=0.01, seed=0):
    """``latent`` strong dimensions embedded in ``n_features`` noisy ones; also the basis."""
    rng = np.random.default_rng(seed)
    basis, _ = np.linalg.qr(rng.standard_normal((n_features, latent)))
    z = rng.standard_normal((n_samples, latent)) * np.array([3.0, 2.0, 1.0])[:latent]
    x = z @ basis.T + noise * rng.standard_normal((n_samples, n_features))
    return torch.tensor(x), basis


def align_signs(ours, reference):
    """Flip the columns of ``ours`` to agree in sign with ``reference`` (both [m, n])."""
    signs = np.sign(np.sum(ours * reference, axis=0))
    return ours * signs


def r_squared(features, target):
    design = torch.cat([features, torch.ones(features.shape[0], 1, dtype=features.dtype)], 1)
    coef = torch.linalg.lstsq(design, target[:, None]).solution
    residual = target[:, None] - design @ coef
    return float(1 - residual.var() / target.var())


def all_reducers(n_features):
    return {
        "pca": PCA(n_features),
        "rwpca_rows": ReturnWeightedPCA(n_features, weighting="rows"),
        "rwpca_cov": ReturnWeightedPCA(n_features, weighting="cov"),
        "kpca": KernelRWPCA(n_features, explained_variance=0.95, landmarks=64),
        "pre_pca": PrePCA(n_features),
        "cmi": CMISelector(n_features, k=3),
    }


# ----------------------------------------------------------------------------------------------
# PCA family against scikit-learn
# ----------------------------------------------------------------------------------------------

UNIFORM_VARIANTS = [
    ("pca", lambda: PCA(explained_variance=0.99), None),
    ("rows, no weights", lambda: ReturnWeightedPCA(weighting="rows"), None),
    ("rows, ones", lambda: ReturnWeightedPCA(weighting="rows"), 1.0),
    ("rows, constant 0.3", lambda: ReturnWeightedPCA(weighting="rows"), 0.3),
    ("cov, ones", lambda: ReturnWeightedPCA(weighting="cov"), 1.0),
    ("cov, constant 1e-20", lambda: ReturnWeightedPCA(weighting="cov"), 1e-20),
]


@pytest.mark.parametrize(
    "label, build, weight", UNIFORM_VARIANTS, ids=[v[0] for v in UNIFORM_VARIANTS]
)
def test_uniform_weights_equal_sklearn_pca(label, build, weight):
    x = decaying_spectrum_data()
    reference = SklearnPCA(n_components=0.99).fit(x)
    weights = None if weight is None else torch.full((x.shape[0],), weight, dtype=torch.float64)
    reducer = build().double().fit(torch.tensor(x), weights)

    assert reducer.n_components == reference.n_components_
    ours = reducer.components.numpy()
    np.testing.assert_allclose(
        align_signs(ours, reference.components_.T), reference.components_.T, atol=1e-8
    )
    np.testing.assert_allclose(
        reducer.explained_variance_ratio.numpy(), reference.explained_variance_ratio_, rtol=1e-8
    )
    np.testing.assert_allclose(reducer.mean.numpy(), reference.mean_, atol=1e-10)
    projected = reducer(torch.tensor(x)).numpy()
    np.testing.assert_allclose(
        align_signs(projected, reference.transform(x)), reference.transform(x), atol=1e-7
    )


def test_explained_variance_units():
    """Sample covariance (N - 1) for PCA and rows; the weighted covariance divides by sum d."""
    x = decaying_spectrum_data()
    n = x.shape[0]
    reference = SklearnPCA(n_components=0.99).fit(x)
    for reducer, factor in [
        (PCA(), 1.0),
        (ReturnWeightedPCA(weighting="rows"), 1.0),
        (ReturnWeightedPCA(weighting="cov"), (n - 1) / n),
    ]:
        reducer.double().fit(torch.tensor(x))
        np.testing.assert_allclose(
            reducer.explained_variance.numpy(), reference.explained_variance_ * factor, rtol=1e-8
        )


def test_all_components_match_sklearn_full_spectrum():
    x = decaying_spectrum_data(n_features=12)
    reference = SklearnPCA().fit(x)
    reducer = PCA(explained_variance=1.0).double().fit(torch.tensor(x))
    assert reducer.n_components == 12
    np.testing.assert_allclose(
        reducer.explained_variance_ratio.numpy(), reference.explained_variance_ratio_, rtol=1e-8
    )


@pytest.mark.parametrize("threshold", [0.5, 0.8, 0.9, 0.95, 0.999])
def test_number_of_components_matches_sklearn_for_thresholds(threshold):
    x = decaying_spectrum_data(seed=3)
    reference = SklearnPCA(n_components=threshold).fit(x)
    assert (
        PCA(explained_variance=threshold).fit(torch.tensor(x)).n_components
        == reference.n_components_
    )


def test_float32_input_matches_sklearn_and_keeps_dtype():
    x = decaying_spectrum_data().astype(np.float32)
    reference = SklearnPCA(n_components=0.99).fit(x.astype(np.float64))
    reducer = ReturnWeightedPCA().fit(torch.tensor(x), torch.ones(x.shape[0]))
    assert reducer.components.dtype == torch.float32
    out = reducer(torch.tensor(x))
    assert out.dtype == torch.float32 and out.shape == (x.shape[0], reference.n_components_)
    np.testing.assert_allclose(
        align_signs(out.numpy(), reference.transform(x)), reference.transform(x), atol=1e-3
    )


def test_sign_convention_largest_entry_positive():
    reducer = PCA().fit(torch.tensor(decaying_spectrum_data()))
    components = reducer.components
    largest = components.abs().argmax(dim=0)
    assert (components[largest, torch.arange(components.shape[1])] > 0).all()


# ----------------------------------------------------------------------------------------------
# Planted structure and return weighting
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "reducer",
    [PCA(), ReturnWeightedPCA(weighting="rows"), ReturnWeightedPCA(weighting="cov")],
    ids=["pca", "rows", "cov"],
)
def test_planted_low_dimensional_signal_is_recovered(reducer):
    x, basis = planted_signal()
    weights = torch.rand(x.shape[0], generator=torch.Generator().manual_seed(1)) + 0.5
    reducer.fit(x, weights)
    assert reducer.n_components == 3
    angles = scipy.linalg.subspace_angles(reducer.components.double().numpy(), basis)
    assert np.max(angles) < 0.01


def two_sided_goal_data(n_samples=2000, seed=0):
    """x0: irrelevant, std 3 (variance 9). x1: 90 % near 0 (std 0.5), 10 % 'good' samples at
    +-4, so its overall variance is ~1.8 < 9. The return is |x1|."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n_samples, 5, generator=g) * torch.tensor([3.0, 0.5, 0.2, 0.2, 0.2])
    good = torch.rand(n_samples, generator=g) < 0.1
    side = torch.where(torch.rand(n_samples, generator=g) < 0.5, -1.0, 1.0)
    x[good, 1] = 4.0 * side[good] + 0.1 * torch.randn(int(good.sum()), generator=g)
    return x, x[:, 1].abs()


def one_sided_goal_data(n_samples=2000, seed=0):
    """As above, but the 10 % good samples all sit at x1 = +4 and the return is x1."""
    x, _ = two_sided_goal_data(n_samples, seed)
    x[:, 1] = x[:, 1].abs() * (x[:, 1].abs() > 2) + x[:, 1] * (x[:, 1].abs() <= 2)
    return x, x[:, 1]


def reps_like_weights(returns, eta):
    return torch.exp((returns - returns.max()) / eta)


def leading_feature(reducer):
    return int(reducer.components[:, 0].abs().argmax())


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("weighting", ["rows", "cov"])
def test_peaked_weights_rank_return_relevant_low_variance_direction_first(weighting, seed):
    x, returns = two_sided_goal_data(seed=seed)
    d = reps_like_weights(returns, eta=0.5)
    assert leading_feature(PCA().fit(x)) == 0  # the high-variance irrelevant direction
    reducer = ReturnWeightedPCA(weighting=weighting).fit(x, d)
    assert leading_feature(reducer) == 1
    assert reducer.components[1, 0].abs() > 0.95


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rows_weighting_points_at_the_goal_where_cov_does_not(seed):
    """One-sided goal: Cov(D Phi) ranks the direction towards the high-return states first;
    the weighted covariance measures the spread among them (tiny along x1) and keeps x0."""
    x, returns = one_sided_goal_data(seed=seed)
    d = reps_like_weights(returns, eta=0.5)
    assert leading_feature(ReturnWeightedPCA(weighting="rows").fit(x, d)) == 1
    assert leading_feature(ReturnWeightedPCA(weighting="cov").fit(x, d)) == 0
    assert leading_feature(PCA().fit(x)) == 0


def test_cov_weighting_equals_numpy_weighted_eigendecomposition():
    x = decaying_spectrum_data(n_features=8)
    d = np.random.default_rng(5).exponential(size=x.shape[0])
    mean = np.average(x, axis=0, weights=d)
    covariance = np.cov(x, rowvar=False, aweights=d, bias=True)
    eigenvalues, eigenvectors = np.linalg.eigh(covariance)
    eigenvalues, eigenvectors = eigenvalues[::-1], eigenvectors[:, ::-1]

    reducer = ReturnWeightedPCA(weighting="cov", explained_variance=1.0).double()
    reducer.fit(torch.tensor(x), torch.tensor(d))
    np.testing.assert_allclose(reducer.explained_variance.numpy(), eigenvalues, rtol=1e-9)
    np.testing.assert_allclose(reducer.mean.numpy(), mean, atol=1e-12)
    ours = reducer.components.numpy()
    np.testing.assert_allclose(align_signs(ours, eigenvectors), eigenvectors, atol=1e-8)


def test_rows_weighting_equals_numpy_covariance_of_weighted_rows():
    x = decaying_spectrum_data(n_features=8)
    d = np.random.default_rng(6).exponential(size=x.shape[0])
    eigenvalues, eigenvectors = np.linalg.eigh(np.cov(d[:, None] * x / d.mean(), rowvar=False))
    eigenvectors = eigenvectors[:, ::-1]
    reducer = ReturnWeightedPCA(weighting="rows", explained_variance=1.0).double()
    reducer.fit(torch.tensor(x), torch.tensor(d))
    np.testing.assert_allclose(reducer.explained_variance.numpy(), eigenvalues[::-1], rtol=1e-9)
    np.testing.assert_allclose(reducer.mean.numpy(), x.mean(axis=0), atol=1e-12)
    np.testing.assert_allclose(
        align_signs(reducer.components.numpy(), eigenvectors), eigenvectors, atol=1e-8
    )


@pytest.mark.parametrize("weighting", ["rows", "cov"])
def test_weights_are_scale_invariant(weighting):
    x, returns = two_sided_goal_data()
    d = reps_like_weights(returns, eta=1.0).double()
    reference = ReturnWeightedPCA(weighting=weighting).double().fit(x.double(), d)
    for scale in (1e-200, 1e-3, 7.0, 1e200):
        scaled = ReturnWeightedPCA(weighting=weighting).double().fit(x.double(), d * scale)
        assert scaled.n_components == reference.n_components
        torch.testing.assert_close(scaled.components, reference.components, rtol=0, atol=1e-9)
        torch.testing.assert_close(scaled.mean, reference.mean, rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------------------------
# Dimension rules
# ----------------------------------------------------------------------------------------------


def shrinking_component_batches(seed=0):
    """Three latent directions; the third's std falls from 3 to 0.3 between the batches."""
    rng = np.random.default_rng(seed)
    basis, _ = np.linalg.qr(rng.standard_normal((10, 3)))

    def batch(third_std):
        z = rng.standard_normal((2000, 3)) * np.array([10.0, 10.0, third_std])
        return torch.tensor(z @ basis.T + 0.001 * rng.standard_normal((2000, 10)))

    return batch(3.0), batch(0.3)


def test_threshold_drops_a_shrinking_component_and_monotone_keeps_it():
    wide, narrow = shrinking_component_batches()
    threshold = PCA(dims_rule="threshold").fit(wide)
    monotone = PCA(dims_rule="monotone").fit(wide)
    assert threshold.n_components == monotone.n_components == 3
    assert threshold.fit(narrow).n_components == 2
    assert monotone.fit(narrow).n_components == 3
    # monotone still lets n grow
    assert monotone.fit(torch.randn(500, 10, dtype=torch.float64)).n_components > 3


def test_monotone_memory_survives_state_dict():
    wide, narrow = shrinking_component_batches()
    fitted = ReturnWeightedPCA(dims_rule="monotone").fit(wide)
    fresh = ReturnWeightedPCA(dims_rule="monotone")
    fresh.load_state_dict(fitted.state_dict())
    assert fresh.fit(narrow).n_components == 3


def test_max_components_clips_and_monotone_respects_it():
    x = torch.randn(300, 12)
    assert PCA(max_components=4).fit(x).n_components == 4
    assert PCA(max_components=4, dims_rule="monotone").fit(x).fit(x[:, :12] * 0.1).n_components == 4


def test_full_explained_variance_keeps_only_nonnegligible_components():
    x, _ = planted_signal(noise=0.0)
    assert PCA(explained_variance=1.0).fit(x).n_components == 3


@pytest.mark.parametrize("name", list(all_reducers(6)))
def test_single_sample_and_rank_deficient_batches_give_valid_reducers(name):
    for batch in (torch.randn(1, 6), torch.ones(20, 6), torch.randn(20, 2) @ torch.randn(2, 6)):
        reducer = all_reducers(6)[name].fit(batch, torch.rand(batch.shape[0]) + 0.1)
        out = reducer(torch.randn(4, 6))
        assert reducer.n_components >= 1 and out.shape == (4, reducer.n_components)
        assert torch.isfinite(out).all()


# ----------------------------------------------------------------------------------------------
# Module behaviour: identity before fitting, inference of m, state_dict, devices and dtypes
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["none", "pca", "rwpca", "kpca", "pre_pca", "cmi"])
def test_identity_before_first_fit(name):
    reducer = make_reducer(name, 7, **({"k": 3} if name == "cmi" else {}))
    x = torch.randn(5, 7)
    assert reducer.n_features == 7 and reducer.n_components == 7
    torch.testing.assert_close(reducer(x), x)


@pytest.mark.parametrize("name", ["none", "pca", "rwpca", "kpca", "pre_pca", "cmi"])
def test_n_features_inferred_at_first_fit(name):
    reducer = make_reducer(name, None, **({"k": 2} if name == "cmi" else {}))
    x = torch.randn(200, 5)
    torch.testing.assert_close(reducer(x), x)  # unknown width: the identity
    reducer.fit(x, torch.rand(200) + 0.1, returns=x[:, 0])
    assert reducer.n_features == 5
    assert reducer(x).shape == (200, reducer.n_components)
    with pytest.raises(ValueError, match="n_features=5"):
        reducer(torch.randn(3, 6))


@pytest.mark.parametrize("name", list(all_reducers(9)))
def test_state_dict_round_trip_into_fresh_module_with_other_shapes(name):
    x, _ = planted_signal(n_samples=300, n_features=9)
    x = x.float()
    returns = x[:, 0] + x[:, 1]
    fitted = all_reducers(9)[name].fit(x, torch.rand(300) + 0.1, returns=returns)
    assert fitted.n_components < 9
    for fresh in (all_reducers(9)[name], type(fitted)() if name != "cmi" else CMISelector(k=3)):
        fresh.load_state_dict(fitted.state_dict())
        assert fresh.n_features == 9 and fresh.n_components == fitted.n_components
        torch.testing.assert_close(fresh(x), fitted(x))


@pytest.mark.parametrize("name", list(all_reducers(9)))
def test_moves_to_float64_and_back(name):
    x, _ = planted_signal(n_samples=300, n_features=9)
    x = x.float()
    reducer = all_reducers(9)[name].fit(x, torch.rand(300) + 0.1, returns=x[:, 0])
    expected = reducer(x)
    reducer.to("cpu", torch.float64)
    out = reducer(x.double())
    assert out.dtype == torch.float64
    torch.testing.assert_close(out.float(), expected, rtol=1e-4, atol=1e-4)
    assert reducer(x).dtype == torch.float32  # output follows the input's dtype
    reducer.fit(x.double(), torch.rand(300, dtype=torch.float64) + 0.1, returns=x[:, 0].double())
    float_buffers = [b for b in reducer.buffers() if b.is_floating_point()]
    assert all(b.dtype == torch.float64 for b in float_buffers)
    reducer.to(torch.float32)
    assert reducer(x).dtype == torch.float32


def test_batched_leading_dimensions_and_integer_inputs():
    x = torch.randint(0, 20, (100, 6))
    reducer = PCA().fit(x.float())
    out = reducer(x.float().reshape(4, 25, 6))
    assert out.shape == (4, 25, reducer.n_components)
    torch.testing.assert_close(reducer(x), reducer(x.float()))


def test_pre_pca_is_frozen_after_first_fit():
    first = torch.randn(500, 6) * torch.tensor([5.0, 1, 1, 1, 1, 1])
    reducer = PrePCA(explained_variance=0.5).fit(first)
    state = {key: value.clone() for key, value in reducer.state_dict().items()}
    reducer.fit(torch.randn(500, 6) * torch.tensor([1.0, 1, 1, 1, 1, 9]), torch.rand(500))
    for key, value in reducer.state_dict().items():
        torch.testing.assert_close(value, state[key])
    fresh = PrePCA(6)
    fresh.load_state_dict(reducer.state_dict())
    assert bool(fresh.fitted)
    fresh.fit(torch.randn(500, 6) * 100)
    torch.testing.assert_close(fresh.components, state["components"])


def test_pre_pca_pretrain_fits_and_freezes():
    reducer = PrePCA(4).pretrain(torch.randn(300, 4) * torch.tensor([9.0, 1.0, 1.0, 1.0]))
    assert leading_feature(reducer) == 0
    reducer.fit(torch.randn(300, 4) * torch.tensor([1.0, 1.0, 1.0, 9.0]))
    assert leading_feature(reducer) == 0


def test_identity_reducer():
    reducer = Identity(3)
    x = torch.randn(4, 3)
    assert reducer.fit(x) is reducer and reducer(x) is x and reducer.n_components == 3


# ----------------------------------------------------------------------------------------------
# Kernel rwPCA
# ----------------------------------------------------------------------------------------------


def noisy_circle(n_samples, seed):
    g = torch.Generator().manual_seed(seed)
    angle = torch.rand(n_samples, generator=g) * 2 * math.pi
    ring = torch.stack([angle.cos(), angle.sin()], 1) + 0.05 * torch.randn(
        n_samples, 2, generator=g
    )
    return torch.cat([ring, 0.05 * torch.randn(n_samples, 3, generator=g)], 1), angle


def test_kernel_projects_new_points_with_the_right_shape():
    x, _ = noisy_circle(400, seed=0)
    reducer = KernelRWPCA(explained_variance=0.99, landmarks=100).fit(x, torch.rand(400))
    assert reducer.landmarks.shape == (100, 5)
    new, _ = noisy_circle(30, seed=1)
    out = reducer(new.reshape(3, 10, 5))
    assert out.shape == (3, 10, reducer.n_components) and torch.isfinite(out).all()


def test_kernel_features_linearise_a_nonlinear_function_of_a_circle():
    """cos(2 angle) on a circle is no linear function of the state (PCA: R^2 ~ 0); the kernel
    components make it one (R^2 > 0.95) on new points."""
    x, _ = noisy_circle(600, seed=0)
    test_x, test_angle = noisy_circle(600, seed=1)
    target = (2 * test_angle).cos()
    kernel = KernelRWPCA(explained_variance=0.999, landmarks=300).fit(x)
    linear = PCA(explained_variance=0.999).fit(x)
    assert kernel.n_components <= 10
    assert r_squared(kernel(test_x), target) > 0.95
    assert r_squared(linear(test_x), target) < 0.1


def numpy_weighted_kernel_pca(x, d, x_new):
    """The paper's Cov(D K) with all samples as landmarks and the median heuristic."""
    sq = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    bandwidth = np.median(np.sqrt(sq[np.triu_indices(len(x), 1)]))
    kernel = np.exp(-sq / (2 * bandwidth**2))
    eigenvalues, eigenvectors = np.linalg.eigh(np.cov(d[:, None] * kernel, rowvar=False))
    eigenvectors = eigenvectors[:, ::-1]
    new_kernel = np.exp(-((x_new[:, None, :] - x[None, :, :]) ** 2).sum(-1) / (2 * bandwidth**2))
    return bandwidth, eigenvalues[::-1], (new_kernel - kernel.mean(axis=0)) @ eigenvectors


def test_kernel_rwpca_equals_numpy_when_every_sample_is_a_landmark():
    rng = np.random.default_rng(0)
    x, x_new = rng.standard_normal((120, 4)), rng.standard_normal((10, 4))
    d = rng.exponential(size=120)
    bandwidth, eigenvalues, projection = numpy_weighted_kernel_pca(x, d / d.mean(), x_new)
    reducer = KernelRWPCA(explained_variance=0.99, landmarks=1000).double()
    reducer.fit(torch.tensor(x), torch.tensor(d))
    n = reducer.n_components
    assert float(reducer.bandwidth) == pytest.approx(bandwidth, rel=1e-9)
    np.testing.assert_allclose(reducer.explained_variance.numpy(), eigenvalues[:n], rtol=1e-7)
    ours = reducer(torch.tensor(x_new)).numpy()
    np.testing.assert_allclose(align_signs(ours, projection[:, :n]), projection[:, :n], atol=1e-7)


def test_kernel_landmarks_are_a_seeded_subset():
    x = torch.randn(500, 3)
    a = KernelRWPCA(landmarks=50, seed=3).fit(x)
    b = KernelRWPCA(landmarks=50, seed=3).fit(x)
    c = KernelRWPCA(landmarks=50, seed=4).fit(x)
    torch.testing.assert_close(a.landmarks, b.landmarks)
    assert not torch.equal(a.landmarks, c.landmarks)
    rows = {tuple(row.tolist()) for row in x}
    assert all(tuple(row.tolist()) in rows for row in a.landmarks)


def test_kernel_fixed_bandwidth_is_used():
    reducer = KernelRWPCA(landmarks=50, bandwidth=2.5).fit(torch.randn(100, 3))
    assert float(reducer.bandwidth) == 2.5


# ----------------------------------------------------------------------------------------------
# CMI selection
# ----------------------------------------------------------------------------------------------


def test_mutual_information_matches_sklearn():
    rng = np.random.default_rng(0)
    x = rng.integers(0, 5, 3000)
    y = (x + rng.integers(0, 3, 3000)) % 4
    counts = np.zeros((5, 4))
    np.add.at(counts, (x, y), 1)
    ours = reducers.mutual_information_from_counts(torch.tensor(counts)[None])[0]
    assert float(ours) == pytest.approx(mutual_info_score(x, y), rel=1e-10)


def test_conditional_mutual_information_matches_sklearn_per_slice():
    rng = np.random.default_rng(1)
    z = rng.integers(0, 3, 4000)
    x = (z + rng.integers(0, 2, 4000)) % 4
    y = (x * z + rng.integers(0, 2, 4000)) % 5
    counts = np.zeros((4, 5, 3))
    np.add.at(counts, (x, y, z), 1)
    expected = sum(np.mean(z == v) * mutual_info_score(x[z == v], y[z == v]) for v in range(3))
    ours = reducers.conditional_mutual_information_from_counts(torch.tensor(counts)[None])[0]
    assert float(ours) == pytest.approx(expected, rel=1e-10)


def brute_force_cmim(codes, target, k):
    """Textbook CMIM with sklearn's mutual information (no laziness, no vectorisation)."""
    m = codes.shape[1]

    def cmi(j, s):
        return sum(
            np.mean(codes[:, s] == v)
            * mutual_info_score(codes[codes[:, s] == v, j], target[codes[:, s] == v])
            for v in np.unique(codes[:, s])
        )

    scores = np.array([mutual_info_score(codes[:, j], target) for j in range(m)])
    selected = []
    for _ in range(k):
        remaining = [j for j in range(m) if j not in selected]
        best = max(remaining, key=lambda j: scores[j])
        selected.append(best)
        for j in remaining:
            if j != best:
                scores[j] = min(scores[j], cmi(j, best))
    return selected


@pytest.mark.parametrize("seed", [0, 1])
def test_lazy_cmim_equals_brute_force_cmim(seed):
    rng = np.random.default_rng(seed)
    latent = rng.integers(0, 4, (600, 4))
    codes = np.concatenate(
        [latent, (latent[:, :2] + rng.integers(0, 2, (600, 2))) % 4, rng.integers(0, 4, (600, 6))],
        1,
    )
    target = (latent[:, 0] + 2 * latent[:, 1] + latent[:, 2] * latent[:, 3]) % 6
    expected = brute_force_cmim(codes, target, k=8)
    selected, _ = reducers.cmim_select(
        torch.tensor(codes.T.copy()),
        torch.tensor(target),
        8,
        bins=4,
        target_bins=6,
        candidates_per_round=2,
    )
    assert selected.tolist() == expected


def planted_cmi_features(n_samples=3000, seed=0):
    """0: strong, 1: a copy of 0, 2: weaker independent signal, 3-8: noise, 9-11: constant."""
    g = torch.Generator().manual_seed(seed)
    strong, weak = torch.randn(n_samples, generator=g), torch.randn(n_samples, generator=g)
    noise = torch.randn(n_samples, 6, generator=g)
    constant = torch.full((n_samples, 3), 5.0)
    features = torch.cat([strong[:, None], strong[:, None], weak[:, None], noise, constant], 1)
    returns = 3 * strong + weak + 0.1 * torch.randn(n_samples, generator=g)
    return features, returns


def test_cmi_picks_return_carrying_features_over_redundant_noise_and_constant_ones():
    features, returns = planted_cmi_features()
    reducer = CMISelector(k=2).fit(features, returns=returns)
    selected = reducer.selected.tolist()
    assert selected[0] in (0, 1) and selected[1] == 2  # the copy of 0 adds nothing
    assert reducer(features).shape == (3000, 2)
    torch.testing.assert_close(
        reducer(features), features[:, selected] - features[:, selected].mean(0)
    )
    everything = CMISelector(k=12).fit(features, returns=returns).selected.tolist()
    assert set(everything[-3:]) == {9, 10, 11}  # constant features last
    assert set(everything[:3]) == {0, 1, 2} or everything[:2] in ([0, 2], [1, 2])
    marginal = reducer.marginal_information
    assert torch.all(marginal[9:] == 0) and torch.all(marginal[3:9] < marginal[2])


def test_cmi_uses_weights_when_no_returns_and_needs_one_of_them():
    features, returns = planted_cmi_features()
    weights = torch.exp((returns - returns.max()) / 2.0)
    assert CMISelector(k=1).fit(features, weights).selected.tolist()[0] in (0, 1)
    with pytest.raises(ValueError, match="returns or weights"):
        CMISelector(k=1).fit(features)


def test_cmi_without_k_takes_pca_dimension_of_first_batch_and_keeps_it():
    x, _ = planted_signal(n_samples=500, n_features=12)
    reducer = CMISelector().fit(x, returns=x[:, 0])
    assert reducer.n_components == 3
    assert reducer.fit(torch.randn(500, 12), returns=torch.randn(500)).n_components == 3


def test_cmi_uncentred_forward_is_plain_selection():
    features, returns = planted_cmi_features(n_samples=500)
    reducer = CMISelector(k=3, center=False).fit(features, returns=returns)
    torch.testing.assert_close(reducer(features), features[:, reducer.selected])


@pytest.mark.slow  # a wall-clock assertion: make test-slow
def test_cmi_full_size_is_reasonably_fast():
    """N=25000 samples, m=441 pixel-like features, k=256 (the paper's pixelworld setting):
    the bound is 3 s, ten times what it takes on an idle 2-core machine (docs/method.md,
    "Defaults"), allowing for a busy one."""
    g = torch.Generator().manual_seed(0)
    position = torch.randint(0, 441, (25000,), generator=g)
    pixels = torch.zeros(25000, 441)
    pixels[torch.arange(25000), position] = -5.0
    pixels[:, 200:221] = -10.0 * (torch.rand(25000, 21, generator=g) > 0.1)
    returns = -(position.float() - 300).abs()
    start = time.perf_counter()
    reducer = CMISelector(441, k=256).fit(pixels, returns=returns)
    elapsed = time.perf_counter() - start
    assert reducer.n_components == 256 and len(set(reducer.selected.tolist())) == 256
    assert elapsed < 3.0


# ----------------------------------------------------------------------------------------------
# Errors
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", [0.0, -0.1, 1.5, float("nan")])
def test_explained_variance_must_be_a_fraction(value):
    refused = rf"explained_variance must be a number in \(0, 1\], got {value!r}"
    for cls in (PCA, ReturnWeightedPCA, KernelRWPCA, PrePCA):
        with pytest.raises(ValueError, match=refused):
            cls(explained_variance=value)


def test_unknown_choices_are_rejected():
    with pytest.raises(ValueError, match="weighting must be one of rows, cov"):
        ReturnWeightedPCA(weighting="diag")
    with pytest.raises(ValueError, match="dims_rule must be one of threshold, monotone"):
        PCA(dims_rule="sometimes")
    with pytest.raises(ValueError, match="max_components"):
        PCA(max_components=0)
    with pytest.raises(ValueError, match="landmarks"):
        KernelRWPCA(landmarks=0)
    with pytest.raises(ValueError, match="bandwidth"):
        KernelRWPCA(bandwidth=-1.0)
    with pytest.raises(ValueError, match="k must be at most n_features=4"):
        CMISelector(4, k=5)


def test_make_reducer_names():
    for name in ("none", "pca", "rwpca", "kpca", "pre_pca", "cmi"):
        assert make_reducer(name, 5, **({"k": 2} if name == "cmi" else {})).n_features == 5
    with pytest.raises(ValueError, match="none, pca, rwpca, kpca, pre_pca, cmi"):
        make_reducer("ica", 5)
    with pytest.raises(TypeError):
        make_reducer("pca", 5, landmarks=10)
    assert isinstance(make_reducer("pca", 5, strict=False, landmarks=10, k=None), PCA)


@pytest.mark.parametrize("name", list(all_reducers(4)))
def test_fit_argument_errors(name):
    reducer = all_reducers(4)[name]
    x = torch.randn(10, 4, generator=torch.Generator().manual_seed(0))
    ones = torch.ones(10)
    with_inf = x.clone()
    with_inf[3, 1] = float("inf")  # one non-finite entry, whatever the draw
    cases = [
        ((torch.randn(10),), "2-D tensor"),
        ((torch.randn(2, 10, 4),), "2-D tensor"),
        ((torch.randn(10, 5), ones), "n_features=4"),
        ((torch.randn(0, 4), torch.ones(0)), "at least one sample"),
        ((x, torch.ones(9)), r"weights must be a tensor of shape \[N\]"),
        ((x, -ones), "non-negative"),
        ((x, torch.zeros(10)), "positive sum"),
        ((x, torch.full((10,), float("nan"))), "weights must be finite"),
        ((with_inf, ones), "features must be finite"),
    ]
    for args, message in cases:
        with pytest.raises(ValueError, match=message):
            reducer.fit(*args, returns=ones if name == "cmi" and len(args) < 2 else None)
    with pytest.raises(ValueError, match="n_features=4"):
        reducer(torch.randn(3, 5))


# ---------------------------------------------------------------- Gram matrix, streamed moments
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gram_matrix_is_the_full_product(dtype):
    x = torch.randn(500, 13, dtype=dtype)
    gram = reducers.gram_matrix(x)
    assert gram.dtype == dtype and gram.shape == (13, 13)
    expected = x.double().T @ x.double()
    tolerance = 1e-12 if dtype == torch.float64 else 1e-4
    torch.testing.assert_close(gram.double(), expected, rtol=tolerance, atol=tolerance)
    assert torch.equal(gram, gram.T)  # both triangles filled


def test_gram_matrix_keeps_autograd():
    x = torch.randn(20, 3, dtype=torch.float64, requires_grad=True)
    reducers.gram_matrix(x).sum().backward()
    torch.testing.assert_close(x.grad, 2 * x.detach() @ torch.ones(3, 3, dtype=torch.float64))


def test_streamed_covariance_equals_numpy_on_the_concatenation():
    torch.manual_seed(0)
    # a large offset: the shifted accumulation must not lose the small variances
    data = 1e3 + torch.randn(1030, 7, dtype=torch.float64) * torch.tensor([1e-2, 1, 2, 3, 4, 5, 6])
    chunks = list(data.split(250))
    originals = [chunk.clone() for chunk in chunks]
    covariance, mean, n = reducers.streamed_covariance(iter(chunks))
    assert n == 1030
    np.testing.assert_allclose(covariance.numpy(), np.cov(data.numpy(), rowvar=False), rtol=1e-9)
    np.testing.assert_allclose(mean.numpy(), data.numpy().mean(0), rtol=1e-13)
    assert all(torch.equal(a, b) for a, b in zip(chunks, originals, strict=True))  # untouched


def test_streamed_covariance_rejects_no_samples_and_mixed_widths():
    with pytest.raises(ValueError, match="no samples"):
        reducers.streamed_covariance(iter([]))
    with pytest.raises(ValueError, match="n_features=3"):
        reducers.streamed_covariance(iter([torch.randn(5, 3), torch.randn(5, 4)]))


def test_pre_pca_streamed_pretraining_equals_pretraining_on_all_rows():
    torch.manual_seed(1)
    data = torch.randn(2000, 3) @ torch.randn(3, 10) + 0.05 * torch.randn(2000, 10)
    whole = PrePCA(10, explained_variance=0.99).pretrain(data)
    streamed = PrePCA(10, explained_variance=0.99).pretrain_streamed(iter(data.split(300)))
    assert streamed.n_components == whole.n_components and bool(streamed.fitted)
    torch.testing.assert_close(streamed.mean, whole.mean)
    torch.testing.assert_close(streamed.explained_variance, whole.explained_variance)
    torch.testing.assert_close(streamed.components, whole.components, rtol=1e-6, atol=1e-8)
    oracle = SklearnPCA(n_components=0.99, svd_solver="full").fit(data.double().numpy())
    assert streamed.n_components == oracle.n_components_


# ----------------------------------------------------------------------------------------------
# dims_rule="controller": never drop a direction the controller reads
# ----------------------------------------------------------------------------------------------


def controller_case():
    """The narrow batch of shrinking_component_batches and whitened controller means on it that
    read the shrinking third direction (gain 5) or only the two wide ones."""
    _, narrow = shrinking_component_batches()
    basis = torch.linalg.svd(narrow - narrow.mean(0), full_matrices=False)[2]  # rows: directions
    reads_narrow = (narrow @ basis[2]).unsqueeze(-1) * 5.0
    reads_wide = (narrow @ basis[:2].T) @ torch.tensor([[0.3], [-0.2]], dtype=narrow.dtype)
    return narrow, reads_narrow, reads_wide


@pytest.mark.parametrize("cls", [PCA, ReturnWeightedPCA])
def test_controller_rule_keeps_the_direction_the_controller_reads(cls):
    narrow, reads_narrow, reads_wide = controller_case()
    assert cls(dims_rule="threshold").fit(narrow).n_components == 2  # drops the third
    kept = cls(dims_rule="controller", controller_kl=0.05).fit(
        narrow, controller_means=reads_narrow
    )
    assert kept.n_components == 3
    # a controller on the wide directions only lets the threshold rule stand
    wide = cls(dims_rule="controller", controller_kl=0.05).fit(narrow, controller_means=reads_wide)
    assert wide.n_components == 2
    # without the controller's means the rule is the threshold rule
    assert cls(dims_rule="controller").fit(narrow).n_components == 2


@pytest.mark.parametrize("seed", range(3))
def test_controller_dims_kl_matches_least_squares_residuals(seed):
    """Oracle: numpy's lstsq of the means on [1, reduced features] for every prefix n."""
    generator = torch.Generator().manual_seed(seed)
    rows = torch.randn(300, 8, generator=generator, dtype=torch.float64) * torch.logspace(1, -1, 8)
    means = rows @ torch.randn(8, 2, generator=generator, dtype=torch.float64) + 1.0
    reducer = PCA(explained_variance=1.0).fit(rows)
    components, mean = reducer.components.double(), reducer.mean.double()
    for tolerance in (1e-3, 0.1, 1.0, 10.0):
        expected = components.shape[1]
        for n in range(1, components.shape[1] + 1):
            reduced = ((rows - mean) @ components[:, :n]).numpy()
            design = np.hstack([np.ones((300, 1)), reduced])
            coef = np.linalg.lstsq(design, means.numpy(), rcond=None)[0]
            kl = 0.5 * ((means.numpy() - design @ coef) ** 2).sum() / 300
            if kl <= tolerance:
                expected = n
                break
        assert reducers.controller_dims(rows, components, means, tolerance) == expected


def test_controller_rule_is_refused_by_kernel_rwpca():
    with pytest.raises(ValueError, match="controller"):
        KernelRWPCA(dims_rule="controller")

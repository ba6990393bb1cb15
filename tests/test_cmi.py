"""CMI selection (``reducer=cmi``): the sparse CMIM selects exactly what the previous
implementation selected, on pixelworld batches drawn from the env and on planted ties.

The oracle is that implementation (CHANGELOG, "CMI selection"), kept below verbatim as
``_reference_*``: dense joint counts per pair with one ``torch.bincount`` per chunk of pairs,
the lazy greedy step in torch. The new code must give the same selected indices in the same
order, and it gives bit-identical information values, so ties are broken the same way.
"""

import math

import numpy as np
import pytest
import torch

from envs.pixelworld import PixelWorldDynamics, PixelWorldParams
from rwdr.reducers import CMISelector, cmi

# ----------------------------------------------------------------------------------------------
# The reference: the previous rwdr/reducers/cmi.py (selection code only)
# ----------------------------------------------------------------------------------------------


def _reference_uniform_bin_codes(features, bins):
    low = features.min(dim=0).values
    span = features.max(dim=0).values - low
    span = torch.where(span > 0, span, torch.ones_like(span))
    return ((features - low) / span * bins).floor().clamp(0, bins - 1).to(torch.int64)


def _reference_quantile_bin_codes(values, bins):
    inner = torch.linspace(0, 1, bins + 1, dtype=values.dtype, device=values.device)[1:-1]
    edges = torch.quantile(values, inner)
    return torch.bucketize(values.contiguous(), edges, right=True)


def _reference_mutual_information_from_counts(counts):
    counts = counts.to(torch.float64)
    total = counts.sum(dim=(-2, -1), keepdim=True)
    marginal_x = counts.sum(dim=-1, keepdim=True)
    marginal_y = counts.sum(dim=-2, keepdim=True)
    ratio = counts * total / (marginal_x * marginal_y).clamp(min=1)
    terms = torch.where(counts > 0, counts * torch.log(ratio.clamp(min=1e-300)), 0.0)
    return (terms.sum(dim=(-2, -1)) / total[..., 0, 0]).clamp(min=0.0)


def _reference_conditional_mutual_information_from_counts(counts):
    counts = counts.to(torch.float64)
    total = counts.sum(dim=(-3, -2, -1))
    count_z = counts.sum(dim=(-3, -2), keepdim=True)
    count_xz = counts.sum(dim=-2, keepdim=True)
    count_yz = counts.sum(dim=-3, keepdim=True)
    ratio = counts * count_z / (count_xz * count_yz).clamp(min=1)
    terms = torch.where(counts > 0, counts * torch.log(ratio.clamp(min=1e-300)), 0.0)
    return (terms.sum(dim=(-3, -2, -1)) / total).clamp(min=0.0)


def _reference_marginal_information(codes, target, bins, target_bins):
    n_columns = codes.shape[0]
    cells = bins * target_bins
    offsets = torch.arange(n_columns, device=codes.device, dtype=codes.dtype)[:, None] * cells
    index = codes * target_bins + target[None, :].to(codes.dtype) + offsets
    counts = torch.bincount(index.reshape(-1), minlength=n_columns * cells)
    return _reference_mutual_information_from_counts(counts.reshape(n_columns, bins, target_bins))


class _ReferenceConditionalInformationTable:
    def __init__(self, codes, target, bins, target_bins, pairs_per_chunk):
        self.codes = codes.to(torch.int32)
        self.scaled_joint = (self.codes * target_bins + target.to(torch.int32)) * bins
        self.cell_shape = (bins, target_bins, bins)
        cells = bins * target_bins * bins
        n_samples = codes.shape[1]
        self.chunk = pairs_per_chunk
        self.index = torch.empty(pairs_per_chunk, n_samples, dtype=torch.int32)
        self.given = torch.empty(pairs_per_chunk, n_samples, dtype=torch.int32)
        self.offsets = torch.arange(pairs_per_chunk, dtype=torch.int32)[:, None] * cells

    def __call__(self, columns, given):
        pieces = [
            self._chunk(columns[i : i + self.chunk], given[i : i + self.chunk])
            for i in range(0, columns.shape[0], self.chunk)
        ]
        return torch.cat(pieces)

    def _chunk(self, columns, given):
        n_pairs = columns.shape[0]
        index, given_codes = self.index[:n_pairs], self.given[:n_pairs]
        torch.index_select(self.scaled_joint, 0, columns, out=index)
        torch.index_select(self.codes, 0, given, out=given_codes)
        index += given_codes
        index += self.offsets[:n_pairs]
        cells = math.prod(self.cell_shape)
        counts = torch.bincount(index.view(-1), minlength=n_pairs * cells)
        return _reference_conditional_mutual_information_from_counts(
            counts.view(n_pairs, *self.cell_shape)
        )


def _reference_cmim_select(codes, target, k, bins, target_bins, per_round=16, chunk=32):
    n_columns = codes.shape[0]
    marginal = _reference_marginal_information(codes, target, bins, target_bins)
    table = _ReferenceConditionalInformationTable(codes, target, bins, target_bins, chunk)
    scores = marginal.clone()
    scored_against = torch.zeros(n_columns, dtype=torch.int64)
    available = torch.ones(n_columns, dtype=torch.bool)
    selected = []
    for _ in range(k):
        best = _reference_lazy_step(scores, scored_against, available, selected, table, per_round)
        if float(scores[best]) <= 0.0:
            best = int(torch.argmax(torch.where(available, marginal, -1.0)))
        selected.append(best)
        available[best] = False
    return torch.tensor(selected, dtype=torch.int64), marginal


def _reference_lazy_step(scores, scored_against, available, selected, table, per_round):
    selected_tensor = torch.tensor(selected, dtype=torch.int64)
    order = torch.argsort(torch.where(available, scores, -1.0), descending=True, stable=True)
    order = order[: int(available.sum())]
    best, best_score, position = int(order[0]), -math.inf, 0
    while position < order.shape[0] and float(scores[order[position]]) > best_score:
        batch = order[position : position + per_round]
        batch = batch[scores[batch] > best_score]
        position += per_round
        _reference_update(scores, scored_against, batch, selected_tensor, table)
        top = int(batch[torch.argmax(scores[batch])])
        if float(scores[top]) > best_score:
            best, best_score = top, float(scores[top])
    return best


def _reference_update(scores, scored_against, columns, selected, table):
    missing = [(int(c), s) for c in columns for s in selected[int(scored_against[c]) :].tolist()]
    if missing:
        pair_columns = torch.tensor([c for c, _ in missing], dtype=torch.int64)
        pair_given = torch.tensor([s for _, s in missing], dtype=torch.int64)
        information = table(pair_columns, pair_given)
        lowest = torch.full_like(scores, math.inf).scatter_reduce(
            0, pair_columns, information, reduce="amin"
        )
        scores[columns] = torch.minimum(scores[columns], lowest[columns])
    scored_against[columns] = len(selected)


def reference_fit(features, k, weights=None, returns=None, bins=8, target_bins=8):
    """(selected, mean, marginal information) as CMISelector.fit computed them."""
    features = features.to(torch.float64)
    target = returns if returns is not None else weights
    codes = _reference_uniform_bin_codes(features, bins).T.contiguous()
    target_codes = _reference_quantile_bin_codes(target.to(torch.float64), target_bins)
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        selected, marginal = _reference_cmim_select(codes, target_codes, k, bins, target_bins)
    finally:
        torch.set_num_threads(previous)
    return selected, features[:, selected].mean(dim=0), marginal


# ----------------------------------------------------------------------------------------------
# Data: pixelworld batches from the env
# ----------------------------------------------------------------------------------------------


def pixelworld_batch(seed, episodes=8, horizon=200, pixel_noise=0.0):
    """(observations [N, 441], returns-to-go [N], REPS-like weights [N]) of ``episodes``
    episodes of a drifting random controller (samples after a delivery are dropped)."""
    g = torch.Generator().manual_seed(seed)
    dynamics = PixelWorldDynamics(PixelWorldParams(horizon=horizon, pixel_noise=pixel_noise))
    state = dynamics.sample_initial(
        [torch.Generator().manual_seed(1000 * seed + i) for i in range(episodes)]
    )
    drift = 0.03 * torch.randn(episodes, 2, generator=g)
    observations, rewards, alive = [], [], []
    running = torch.ones(episodes, dtype=torch.bool)
    for _ in range(horizon):
        observations.append(dynamics.observe(state, noise=g))
        alive.append(running.clone())
        step = dynamics.step(state, drift + 0.05 * torch.randn(episodes, 2, generator=g))
        rewards.append(step.reward)
        running &= ~step.terminated
        state = step.state
    observations, alive = torch.stack(observations), torch.stack(alive)  # [T, B, ...]
    rewards = torch.stack(rewards) * alive
    returns = rewards.flip(0).cumsum(0).flip(0)
    episode_return = returns[0]
    weights = torch.exp((episode_return - episode_return.max()) / episode_return.std())
    weights = weights.expand_as(returns)
    return observations[alive], returns[alive].double(), weights[alive].double()


@pytest.fixture(scope="module")
def batches():
    return {seed: pixelworld_batch(seed) for seed in (0, 1, 2)}


def assert_fit_matches_reference(features, k, weights=None, returns=None):
    selector = CMISelector(k=k).fit(features, weights, returns=returns)
    selected, mean, marginal = reference_fit(features, k, weights, returns)
    assert selector.selected.tolist() == selected.tolist()
    assert torch.equal(selector.mean, mean.to(selector.mean.dtype))
    assert torch.equal(selector.marginal_information, marginal.to(torch.float32))
    return selector


# ----------------------------------------------------------------------------------------------
# Same selection as the reference
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("target", ["returns", "weights", "zero_weight_rows"])
def test_selection_equals_reference_on_pixelworld_batches(batches, seed, target):
    features, returns, weights = batches[seed]
    if target == "returns":
        assert_fit_matches_reference(features, 40, weights, returns)
    elif target == "weights":
        assert_fit_matches_reference(features, 40, weights)
    else:  # a third of the rows weigh 0: many tied target values
        zeroed = weights * (torch.arange(weights.shape[0]) % 3 != 0)
        assert_fit_matches_reference(features, 40, zeroed)


def test_selection_equals_reference_with_ties_and_constant_columns(batches):
    """Duplicated columns (exact ties at every step), constant ones (zero information, picked
    by the tie rule) and a negated column (its codes mirrored: the same counts in another
    layout, so equal information up to rounding)."""
    features, returns, _ = batches[0]
    constant = torch.full((features.shape[0], 3), 7.0)
    mirrored = -features[:, 100:101]
    features = torch.cat([features[:, :200], features[:, 150:200], constant, mirrored], 1)
    selector = assert_fit_matches_reference(features, 240, returns=returns)
    selected = selector.selected.tolist()
    assert {100, 253} <= set(selected)  # the mirrored copy too
    assert any(j in selected and j + 50 in selected for j in range(150, 200))  # both copies
    assert (selector.marginal_information[selector.selected] == 0).any()  # the zero-tie rule


def test_selection_equals_reference_for_all_columns(batches):
    """k = m: the order of every column, down to the zero-information tail."""
    features, returns, _ = batches[1]
    assert_fit_matches_reference(features[:, ::2], 221, returns=returns)


def test_continuous_features_take_the_dense_path_and_match():
    features, returns, _ = pixelworld_batch(3, episodes=4, horizon=150, pixel_noise=1.0)
    assert cmi.SparseCodes.from_features(features, 8) is None
    assert_fit_matches_reference(features, 30, returns=returns)


def test_value_dense_but_code_sparse_features_take_the_sparse_path_and_match():
    """Continuous values, all distinct, whose range is set by rare outliers: nearly every
    code is the column's lowest. Found sparse from the codes, after the values."""
    g = torch.Generator().manual_seed(6)
    features = torch.randn(1500, 60, generator=g)
    features += 100.0 * (torch.rand(1500, 60, generator=g) < 0.02)
    returns = features[:, 3] + features[:, 7] + torch.randn(1500, generator=g)
    assert cmi.SparseCodes.from_features(features, 8) is None
    codes = cmi.uniform_bin_codes(features.double(), 8).T.contiguous()
    assert cmi.SparseCodes.from_codes(codes, 8) is not None
    assert_fit_matches_reference(features, 30, returns=returns.double())


# ----------------------------------------------------------------------------------------------
# The pieces: codes, tables and information values
# ----------------------------------------------------------------------------------------------


def test_sparse_codes_rebuild_the_dense_codes(batches):
    features = batches[2][0]
    expected = _reference_uniform_bin_codes(features.double(), 8).T
    assert torch.equal(cmi.SparseCodes.from_features(features, 8).dense(), expected)
    assert torch.equal(cmi.SparseCodes.from_codes(expected, 8).dense(), expected)


def _information_pairs(codes, target, given, bins=8, target_bins=8, limit=1.0):
    """(sparse, reference) I(X_c; Y | X_s) for every c and every s in ``given``."""
    sparse = cmi.SparseConditionalInformation(
        cmi.SparseCodes.from_codes(codes, bins, limit), target.numpy(), target_bins
    )
    reference = _ReferenceConditionalInformationTable(codes, target, bins, target_bins, 32)
    columns = torch.arange(codes.shape[0]).repeat(len(given))
    pairs_given = torch.tensor(given).repeat_interleave(codes.shape[0])
    ours = torch.from_numpy(sparse(columns.numpy(), pairs_given.numpy()))
    return ours, reference(columns, pairs_given), sparse


def test_sparse_information_is_bit_identical_to_the_dense_tables(batches):
    features, returns, _ = batches[0]
    codes = _reference_uniform_bin_codes(features.double(), 8).T.contiguous()
    target = _reference_quantile_bin_codes(returns, 8)
    off = (codes != torch.mode(codes, dim=1).values[:, None]).sum(1)
    n_codes = sum((codes == value).any(1).long() for value in range(8))
    # the given columns: the busiest (wall row), a rarely visited one, 3 codes, 1 code, others
    given = [int(off.argmax()), int((off == off[off > 0].min()).nonzero()[0])]
    given += [int(torch.nonzero(n_codes == 3)[0]), int(torch.nonzero(n_codes == 1)[0])]
    given += [0, 220, 440, 230]
    ours, expected, sparse = _information_pairs(codes, target, given)
    assert sparse.row_entries is not None  # pixel rows are about equally wide
    assert torch.equal(ours, expected)
    marginal = cmi.mutual_information_from_counts(sparse.marginal_counts())
    assert torch.equal(marginal, _reference_marginal_information(codes, target, 8, 8))


def test_sparse_information_with_uneven_rows_and_many_codes_is_bit_identical():
    """A few rows off everywhere (the ragged path) and up to 6 codes per column."""
    g = torch.Generator().manual_seed(5)
    n, m = 1200, 40
    codes = torch.zeros(m, n, dtype=torch.int64)
    spots = torch.rand(m, n, generator=g) < 0.05
    codes[spots] = torch.randint(1, 6, (int(spots.sum()),), generator=g)
    codes[:, :6] = torch.randint(0, 8, (m, 6), generator=g)  # wide rows
    codes[7] = 3  # a constant column whose code is not 0
    target = torch.randint(0, 5, (n,), generator=g)
    ours, expected, sparse = _information_pairs(codes, target, list(range(m)), target_bins=5)
    assert sparse.row_entries is None
    assert torch.equal(ours, expected)


@pytest.mark.parametrize("seed", [0, 1])
def test_sparse_path_matches_the_reference_on_small_dense_codes(seed):
    """The brute-force test's problem (codes uniform over 4 values), forced onto the sparse
    path: the same selection as the reference, which test_reducers checks by brute force."""
    rng = np.random.default_rng(seed)
    latent = rng.integers(0, 4, (600, 4))
    noisy = (latent[:, :2] + rng.integers(0, 2, (600, 2))) % 4
    codes = np.concatenate([latent, noisy, rng.integers(0, 4, (600, 6))], 1)
    target = torch.tensor((latent[:, 0] + 2 * latent[:, 1] + latent[:, 2] * latent[:, 3]) % 6)
    codes = torch.tensor(codes.T.copy())
    expected, _ = _reference_cmim_select(codes, target, 12, 4, 6, per_round=2)
    for limit in (0.0, 1.0):  # dense, sparse
        ours, _ = cmi.cmim_select(codes, target, 12, 4, 6, 2, sparse_limit=limit)
        assert ours.tolist() == expected.tolist()


def test_non_finite_features_are_refused_before_the_target():
    features = torch.zeros(50, 4)
    features[3, 2] = float("nan")
    with pytest.raises(ValueError, match="features must be finite"):
        CMISelector(k=1).fit(features)
    features[3, 2] = float("inf")
    with pytest.raises(ValueError, match="features must be finite"):
        CMISelector(k=1).fit(features, returns=torch.ones(50))
    features[:, 1] = float("inf")  # the column's reference value itself
    with pytest.raises(ValueError, match="features must be finite"):
        CMISelector(k=1).fit(features, returns=torch.ones(50))


@pytest.mark.slow  # ~10 s of reference fits at the paper's size
def test_selection_equals_reference_on_full_pixelworld_batches():
    for seed in (10, 11):
        features, returns, weights = pixelworld_batch(seed, episodes=25, horizon=1000)
        assert_fit_matches_reference(features, 251, weights, returns)


# ------------------------------------------------------------------------------------------
# Held features: CMI's re-selection and the trust region
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(4))
def test_cmi_refit_respects_the_kl_bound_when_its_selection_changes(seed):
    """The old controller reads features 0 and 1 (CMI's first selection, against a return of
    those); the window's returns then depend on 4 and 5 only, so CMIM re-selects {4, 5}. Without
    held features no point of the trust region's path is within the bound (the old map cannot be
    expressed on 4 and 5: KL ~ 0.5 |K|^2 / sigma^2 >> 0.9); with them the refit is feasible
    and its KL is within ``policy.kl_bound``."""
    from tensordict import TensorDict

    from rwdr.contextual import ContextualRefitStepper, EpisodeWindow
    from rwdr.objectives import make_algorithm
    from rwdr.policies import LinearGaussianHead
    from rwdr.trust_region import TrustRegion

    bound = 0.9
    generator = torch.Generator().manual_seed(seed)
    n, m, a = 400, 6, 2
    s = torch.randn(n, m, generator=generator)
    reducer = CMISelector(m, k=2, controller_kl=0.1 * bound)
    reducer.fit(s, returns=s[:, 0] + s[:, 1])
    assert sorted(reducer.selected.tolist()) == [0, 1]
    head = LinearGaussianHead(2, a, covariance="full")
    K = 2.0 + torch.rand(a, 2, generator=generator, dtype=torch.float64)
    head.set_parameters(torch.zeros(a, dtype=torch.float64), K, 0.09 * torch.eye(a).double())
    stepper = ContextualRefitStepper(
        make_algorithm("reps", epsilon=bound),
        reducer,
        head,
        EpisodeWindow(n),
        {},
        exclude_key=None,
        trust_region=TrustRegion(bound),
    )
    with torch.no_grad():
        loc, tril = head(reducer(s))
        theta = loc + (tril @ torch.randn(n, a, 1, generator=generator)).squeeze(-1)
    rewards = 3.0 * s[:, 4] - 3.0 * s[:, 5] + 0.05 * torch.randn(n, generator=generator)
    batch = TensorDict(
        observation=s,
        action=theta,
        next=TensorDict(observation=s, reward=rewards[:, None], batch_size=[n]),
        batch_size=[n],
    )
    stepper.step(None, batch)
    chosen = reducer.selected[: reducer.selected.shape[0] - int(reducer.n_held)]
    assert sorted(chosen.tolist()) == [4, 5]  # the selection changed
    assert int(reducer.n_held) > 0  # and held what the controller reads
    assert stepper.last["tr_infeasible"] == 0
    assert stepper.last["kl"] <= bound * (1 + 1e-6)


def test_cmi_without_controller_means_reselects_as_before():
    """The plain re-selection (no trust region): nothing held, k features."""
    generator = torch.Generator().manual_seed(0)
    s = torch.randn(300, 5, generator=generator)
    reducer = CMISelector(5, k=2).fit(s, returns=s[:, 0] + s[:, 1])
    reducer.fit(s, returns=s[:, 3] - s[:, 4])
    assert sorted(reducer.selected.tolist()) == [3, 4] and int(reducer.n_held) == 0


def test_cmi_drops_a_held_feature_the_controller_no_longer_reads():
    """Means that do not depend on the old features: nothing needs holding."""
    generator = torch.Generator().manual_seed(1)
    s = torch.randn(300, 5, generator=generator)
    reducer = CMISelector(5, k=2).fit(s, returns=s[:, 0] + s[:, 1])
    flat = torch.ones(300, 3, dtype=torch.float64)
    reducer.fit(s, returns=s[:, 3] - s[:, 4], controller_means=flat)
    assert int(reducer.n_held) == 0 and reducer.n_components == 2
    reads = torch.stack([s[:, 0].double(), s[:, 1].double()], 1) * 10
    reducer.fit(s, returns=s[:, 0] + s[:, 1])  # back to {0, 1}
    reducer.fit(s, returns=s[:, 3] - s[:, 4], controller_means=reads)
    assert sorted(reducer.selected[2:].tolist()) == [0, 1] and int(reducer.n_held) == 2
    assert reducer.n_components == 4
    # k stays 2 on later fits (held features do not grow the CMIM selection)
    reducer.fit(s, returns=s[:, 3] - s[:, 4], controller_means=flat)
    assert reducer.n_components == 2


def test_cmi_loads_a_checkpoint_from_before_held_features():
    reducer = CMISelector(4, k=2).fit(torch.randn(50, 4), returns=torch.randn(50))
    state = {k: v for k, v in reducer.state_dict().items() if k != "n_held"}
    fresh = CMISelector(4, k=2)
    fresh.load_state_dict(state)
    assert int(fresh.n_held) == 0 and torch.equal(fresh.selected, reducer.selected)


def test_cmi_first_fit_holds_what_the_start_controller_reads():
    """Before its first fit the selector is every feature (the imitation start reads them all):
    the first re-selection holds the ones the start controller needs."""
    generator = torch.Generator().manual_seed(2)
    s = torch.randn(300, 4, generator=generator)
    reducer = CMISelector(4, k=1)
    reads = s[:, [0, 2]].double() * 10  # the start reads features 0 and 2
    reducer.fit(s, returns=s[:, 3], controller_means=reads)
    assert reducer.selected[0].item() == 3
    assert sorted(reducer.selected[1:].tolist()) == [0, 2] and int(reducer.n_held) == 2

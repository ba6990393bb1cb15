"""The dimension rules that read the controller (docs/method.md, "Dimension rules"): ``share`` (the
leading components carry a share of the controller's whitened mean variance), ``union`` (the
threshold's components plus the directions the controller still reads), and the counters
``hysteresis`` and ``gradual``. Oracles: numpy least squares; the failure case: a regulator with
irrelevant features, where the threshold rule collapses."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rwdr import reducers
from rwdr.reducers import PCA, KernelRWPCA, ReturnWeightedPCA


def regulator_batch(seed: int = 0, samples: int = 1500):
    """A batch like task=lqr_irrelevant's late in learning: two controlled state dims with a
    small spread, a wide irrelevant walk, all seen through random mixtures plus noise; the
    controller's whitened means read the state (u = -L x / sigma, sigma small)."""
    g = torch.Generator().manual_seed(seed)
    state = torch.randn(samples, 2, generator=g, dtype=torch.float64) * torch.tensor([0.3, 0.1])
    walk = torch.randn(samples, 2, generator=g, dtype=torch.float64) * 1.5
    mixing = torch.randn(4, 16, generator=g, dtype=torch.float64)
    rows = torch.cat([state, walk], 1) @ mixing
    rows = rows + 0.01 * torch.randn(samples, 16, generator=g, dtype=torch.float64)
    gains = torch.tensor([[-2.0, 0.3], [0.2, -2.5]], dtype=torch.float64)
    means = state @ gains.T / 0.05 + 3.0
    return rows, means


def lstsq_share(rows: torch.Tensor, basis: torch.Tensor, means: torch.Tensor) -> float:
    """R^2 of the means regressed on [1, (rows - mean) @ basis] by numpy's lstsq."""
    x = (rows - rows.mean(0)).numpy() @ basis.numpy()
    design = np.hstack([np.ones((x.shape[0], 1)), x])
    y = means.numpy()
    residual = y - design @ np.linalg.lstsq(design, y, rcond=None)[0]
    return 1.0 - (residual**2).sum() / ((y - y.mean(0)) ** 2).sum()


# -- share ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(3))
def test_carried_shares_match_least_squares(seed):
    rows, means = regulator_batch(seed)
    eigenvectors = reducers.sorted_eigh(reducers.sample_covariance(rows))[1]
    shares = reducers.carried_shares(rows, eigenvectors, means)
    for n in range(1, 7):
        expected = lstsq_share(rows, eigenvectors[:, :n], means)
        assert shares[n - 1].item() == pytest.approx(expected, abs=1e-8)
    assert shares[1] < 0.5 and shares[3] > 0.999  # the walk first, the state 3rd and 4th


def test_share_is_scale_invariant_in_sigma_where_the_kl_rule_is_not():
    """Whitened means scale as 1/sigma. The share rule's n is the same for any sigma; the KL
    rule's n grows as the controller sharpens (why it kept 233 dims on pixelworld)."""
    rows, means = regulator_batch()
    eigenvectors = reducers.sorted_eigh(reducers.sample_covariance(rows))[1]
    centred = means - means.mean(0)
    scales = (1e-3, 0.1, 1.0, 1e3)
    shares = [reducers.controller_share_dims(rows, eigenvectors, centred * s, 0.99) for s in scales]
    assert shares == [4, 4, 4, 4]
    kls = [reducers.controller_dims(rows, eigenvectors, centred * s, 0.1) for s in scales]
    assert kls == [1, 4, 4, 16]  # a broad controller: nothing kept; a sharp one: everything


@pytest.mark.parametrize("cls", [PCA, ReturnWeightedPCA])
def test_share_rule_keeps_the_state_the_threshold_rule_drops(cls):
    rows, means = regulator_batch()
    assert cls(dims_rule="threshold").fit(rows).n_components <= 3  # cuts a state direction
    kept = cls(dims_rule="share").fit(rows, controller_means=means)
    assert kept.n_components >= 4
    # without the controller's means the rule is the threshold rule
    assert cls(dims_rule="share").fit(rows).n_components == cls().fit(rows).n_components


# -- union ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(3))
def test_union_directions_carry_the_controller_with_at_most_a_extra(seed):
    rows, means = regulator_batch(seed)
    eigenvectors = reducers.sorted_eigh(reducers.sample_covariance(rows))[1]
    n = 2  # the walk only: the state is outside
    extra = reducers.controller_union_directions(rows, eigenvectors, n, means, 0.99)
    assert 1 <= extra.shape[1] <= means.shape[1]
    basis = torch.cat([eigenvectors[:, :n], extra], 1)
    torch.testing.assert_close(basis.T @ basis, torch.eye(basis.shape[1], dtype=basis.dtype))
    assert lstsq_share(rows, basis, means) >= 0.99
    # fewer directions would not do: the first n leading alone carry far less
    assert lstsq_share(rows, eigenvectors[:, :n], means) < 0.5
    # share 1, a controller linear in these features (as the old one is in the old reduced
    # features): with its a directions all of its mean map is expressible
    linear = rows @ torch.linalg.lstsq(rows - rows.mean(0), means - means.mean(0)).solution
    every = reducers.controller_union_directions(rows, eigenvectors, n, linear, 1.0)
    assert every.shape[1] == means.shape[1]
    full = torch.cat([eigenvectors[:, :n], every], 1)
    assert lstsq_share(rows, full, linear) > 1 - 1e-9
    # scale invariant too
    scaled = reducers.controller_union_directions(rows, eigenvectors, n, means * 1e4, 0.99)
    torch.testing.assert_close(scaled, extra)


def test_union_adds_nothing_when_the_leading_components_carry_the_controller():
    rows, means = regulator_batch()
    eigenvectors = reducers.sorted_eigh(reducers.sample_covariance(rows))[1]
    assert reducers.controller_union_directions(rows, eigenvectors, 4, means, 0.99).shape[1] == 0
    flat = torch.zeros_like(means) + 2.0  # a constant controller reads nothing
    assert reducers.controller_union_directions(rows, eigenvectors, 1, flat, 0.99).shape[1] == 0


@pytest.mark.parametrize("cls", [PCA, ReturnWeightedPCA])
def test_union_fit_is_the_threshold_basis_plus_the_controllers_directions(cls):
    rows, means = regulator_batch()
    threshold = cls(dims_rule="threshold").fit(rows)
    union = cls(dims_rule="union").fit(rows, controller_means=means)
    n = threshold.n_components
    assert n < union.n_components <= n + means.shape[1]
    torch.testing.assert_close(union.components[:, :n], threshold.components)
    # the stored variances are the covariance's along every kept direction
    covariance = union._covariance_and_mean(rows, None)[0]
    extra = union.components[:, n:].double()
    torch.testing.assert_close(
        union.explained_variance[n:].double(), ((covariance @ extra) * extra).sum(0)
    )
    # round trip through state_dict with its own n
    fresh = cls(n_features=rows.shape[1], dims_rule="union")
    fresh.load_state_dict(union.state_dict())
    torch.testing.assert_close(fresh(rows.float()), union(rows.float()))
    # max_components caps the whole basis
    capped = cls(dims_rule="union", max_components=n).fit(rows, controller_means=means)
    assert capped.n_components == n


def test_controller_rules_are_refused_by_kernel_rwpca():
    for rule in reducers.CONTROLLER_DIMS_RULES:
        with pytest.raises(ValueError, match=rule):
            KernelRWPCA(dims_rule=rule)


# -- hysteresis and gradual ----------------------------------------------------------------------


def wide_and_narrow(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    wide = torch.randn(400, 6, generator=g, dtype=torch.float64) * torch.tensor(
        [3.0, 2.0, 1.0, 1.0, 0.5, 0.5]
    )
    narrow = wide * torch.tensor([1.0, 1.0, 0.01, 0.01, 0.01, 0.01])
    return wide, narrow


def test_hysteresis_lowers_n_only_after_patience_refits_in_a_row():
    wide, narrow = wide_and_narrow()
    n_wide, n_narrow = PCA().fit(wide).n_components, PCA().fit(narrow).n_components
    assert n_narrow < n_wide
    reducer = PCA(dims_rule="hysteresis", dims_patience=3).fit(wide)
    seen = [reducer.fit(narrow).n_components for _ in range(2)]
    assert seen == [n_wide, n_wide]
    reducer.fit(wide)  # asking for more resets the count
    seen = [reducer.fit(narrow).n_components for _ in range(3)]
    assert seen == [n_wide, n_wide, n_narrow]
    # the count survives state_dict (resume computes what the uninterrupted run did)
    again = PCA(dims_rule="hysteresis", dims_patience=3).fit(wide)
    again.fit(narrow)
    copy = PCA(n_features=6, dims_rule="hysteresis", dims_patience=3)
    copy.load_state_dict(again.state_dict())
    assert [copy.fit(narrow).n_components for _ in range(2)] == [n_wide, n_narrow]


@pytest.mark.parametrize("rule", ["union", "union_refit"])
def test_fall_patience_holds_the_union_rules_leading_n_through_a_dip(rule):
    """reducer.fall_patience: the threshold's n (the leading components, not the directions
    union adds) falls only after that many refits in a row asked for fewer; the count and the
    held n survive state_dict; at 1 nothing is held (and no buffer is added)."""
    wide, narrow = wide_and_narrow()
    n_wide, n_narrow = PCA().fit(wide).n_components, PCA().fit(narrow).n_components
    assert n_narrow < n_wide
    reads = narrow[:, 5:6] * 100.0  # the controller reads a direction the threshold drops
    plain = PCA(dims_rule=rule).fit(wide, controller_means=reads)
    assert plain.fit(narrow, controller_means=reads).n_components == n_narrow + 1
    assert "dims_pending" not in dict(plain.named_buffers())
    reducer = PCA(dims_rule=rule, fall_patience=3).fit(wide, controller_means=reads)
    seen = [reducer.fit(narrow, controller_means=reads).n_components for _ in range(2)]
    assert seen == [n_wide, n_wide]  # held: the leading n_wide carry the controller already
    halfway = PCA(n_features=6, dims_rule=rule, fall_patience=3)
    halfway.load_state_dict(reducer.state_dict())
    for copy in (reducer, halfway):
        # the third in a row falls; later fits at the same threshold n stay there: the count
        # compares the leading n, not the n + 1 kept with the direction union adds
        seen = [copy.fit(narrow, controller_means=reads).n_components for _ in range(3)]
        assert seen == [n_narrow + 1] * 3
    reducer.fit(wide, controller_means=reads)  # n rises at once
    assert reducer.n_components == n_wide
    # after a run of refits asking for less, n falls to the most of them asked for
    middle = wide * torch.tensor([1.0, 1.0, 1.0, 0.01, 0.01, 0.01], dtype=wide.dtype)
    n_middle = PCA().fit(middle).n_components
    assert n_narrow < n_middle < n_wide
    seen = [reducer.fit(rows, controller_means=reads).n_components for rows in (narrow, middle)]
    assert seen == [n_wide, n_wide]
    assert reducer.fit(narrow, controller_means=reads).n_components == n_middle + 1


def test_gradual_lowers_n_by_at_most_one_per_refit():
    wide, narrow = wide_and_narrow()
    n_wide, n_narrow = PCA().fit(wide).n_components, PCA().fit(narrow).n_components
    reducer = PCA(dims_rule="gradual").fit(wide)
    seen = [reducer.fit(narrow).n_components for _ in range(n_wide - n_narrow + 1)]
    assert seen == [*range(n_wide - 1, n_narrow - 1, -1), n_narrow]


# -- the failure case: regulators with irrelevant features, fixed seeds --------------------------


SIGNIFICANT_REFIT = (
    "reducer.dims_rule=union_refit",
    "reducer.controller_share=1.0",
    "reducer.refit_significance=1e-6",
)


@pytest.mark.slow  # learning runs of a rule that is not the default; the unit tests above cover it
@pytest.mark.parametrize("task", ["lqr_irrelevant", "lqr_irrelevant3"])
@pytest.mark.parametrize(
    "rule", [("reducer.dims_rule=union",), SIGNIFICANT_REFIT], ids=["union", "significant_refit"]
)
def test_union_rule_regulators_with_irrelevant_features_never_collapse(task, rule, tmp_path):
    """With dims_rule=threshold every drop of n gave a 7-15x worse next batch on both
    regulators (docs/results/dims_rules/table.md), and ``union_refit`` at controller_share 1.0
    ended lqr_irrelevant3 at 2.2x the optimum. With union, and with union_refit whose refit is
    cut to its significant directions: no batch after iteration 10 worse than 3x the best so
    far, KL within the bound, final within 40% of the LQR optimum."""
    from rwdr.train import run
    from tests.support.cli import read_metrics
    from tests.test_train import EVAL_SEED_OFFSET, LQRParams, lqr_oracle_return, quiet_config

    cfg = quiet_config(
        f"task={task}",
        "reducer=rwpca",
        *rule,
        "iterations=60",
        "eval.every=60",
        "eval.episodes=200",
        "trials=2",
    )
    run(cfg, tmp_path)
    params = LQRParams.from_mapping(cfg.task)
    for seed in (0, 1):
        rows = read_metrics(tmp_path / f"seed={seed}")
        returns = [float(r["train_return"]) for r in rows]
        for i in range(10, len(returns)):
            assert returns[i] >= 3.0 * max(returns[:i]), (seed, i + 1, returns[i])
        assert max(float(r["kl"]) for r in rows) <= cfg.policy.kl_bound + 1e-6
        assert all(r["tr_infeasible"] == "0" for r in rows)
        oracle = lqr_oracle_return(params, 200, seed + EVAL_SEED_OFFSET)
        final = float(rows[-1]["eval_return"])
        assert final >= 1.4 * oracle, (seed, final, oracle)


def one_step_batch(rows: int = 2000, seed: int = 0):
    """[rows, 1] one-step episodes: a feature x of small spread that decides the reward
    -(u + 5 x)^2, beside 5 wide irrelevant ones; the start controller (u ~ N(0, 1)) ignores x."""
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    x = 0.05 * torch.randn(rows, 1, generator=g)
    wide = torch.randn(rows, 5, generator=g)
    observation = torch.cat([x, wide], 1)
    action = torch.randn(rows, 1, generator=g)
    reward = -((action + 5 * x) ** 2)
    flag = torch.ones(rows, 1, dtype=torch.bool)
    step = lambda t: torch.full((rows, 1), t, dtype=torch.long)  # noqa: E731
    nxt = TensorDict(
        observation=observation.clone(),
        reward=reward,
        done=flag,
        terminated=flag.clone(),
        truncated=torch.zeros_like(flag),
        step_count=step(1),
        batch_size=[rows],
    )
    batch = TensorDict(
        observation=observation, action=action, step_count=step(0), next=nxt, batch_size=[rows]
    )
    return batch.unsqueeze(1)  # [rows, T = 1]


@pytest.mark.parametrize(("rule", "keeps"), [("union", False), ("union_refit", True)])
def test_union_refit_lets_in_what_the_new_refit_reads_when_the_start_controller_reads_nothing(
    rule, keeps
):
    """The threshold keeps the 5 wide features and drops x (0.05% of the variance); the start
    controller is 0, so ``union`` has nothing to carry, while ``union_refit`` carries the
    weighted-ML refit on all 6 features, which reads x (the reward's optimum is u = -5 x)."""
    from rwdr.objectives import REPS
    from rwdr.policies import LinearGaussianHead
    from rwdr.refit import RefitStepper

    reducer = ReturnWeightedPCA(6, explained_variance=0.99, dims_rule=rule)
    head = LinearGaussianHead(6, 1)
    stepper = RefitStepper(REPS(epsilon=1.0), reducer, head, 1, {}, use_time_features=False)
    stepper._refit(one_step_batch())
    basis = reducer.components.double()
    x_axis = torch.zeros(6, dtype=torch.float64)
    x_axis[0] = 1.0
    carried = float((basis.T @ x_axis).norm())  # |projection of x's axis onto the kept span|
    assert reducer.n_components == (6 if keeps else 5)
    assert (carried > 0.99) if keeps else (carried < 0.1), carried


def test_basis_around_keeps_the_leading_and_the_extra_directions_in_front():
    rows, means = regulator_batch()
    eigenvectors = reducers.sorted_eigh(reducers.sample_covariance(rows))[1]
    extra = reducers.controller_union_directions(rows, eigenvectors, 2, means, 0.99)
    basis = reducers.basis_around(eigenvectors, 2, extra)
    assert basis.shape == eigenvectors.shape
    torch.testing.assert_close(basis.T @ basis, torch.eye(basis.shape[1], dtype=basis.dtype))
    torch.testing.assert_close(basis[:, :2], eigenvectors[:, :2])
    torch.testing.assert_close(basis[:, 2 : 2 + extra.shape[1]], extra)
    empty = extra[:, :0]
    assert reducers.basis_around(eigenvectors, 2, empty) is eigenvectors


def test_union_refit_carries_the_old_controller_in_full_and_the_refit_to_its_own_share():
    """controller_share 1 and refit_share 0.95: the old controller (linear in the features, as
    it is in the old reduced ones) stays expressible in full, so the trust region can start
    from it, while the refit's small read of a low-variance direction (2% of its whitened
    variance) is left out; one shared share of 1 must carry that read too."""
    rows, _ = regulator_batch()
    centred = rows - rows.mean(0)
    eigenvectors = reducers.sorted_eigh(reducers.sample_covariance(rows))[1]
    n = ReturnWeightedPCA(dims_rule="threshold").fit(rows).n_components
    gains = torch.tensor([[-2.0, 0.3], [0.2, -2.5]], dtype=torch.float64)
    old = centred @ eigenvectors[:, n : n + 2] @ gains  # reads two directions the cut drops
    weakest = eigenvectors[:, -3]  # a direction of noise (the mixtures' 0.01 floor)
    spurious = centred @ weakest
    spurious = spurious / spurious.std() * old.std(0).mean() * 0.15
    refit = old + torch.stack([spurious, -spurious], 1)
    both = torch.cat([old, refit], 1)

    split = ReturnWeightedPCA(dims_rule="union_refit", controller_share=1.0, refit_share=0.95)
    split.fit(rows, controller_means=both)
    kept = split.components.double()
    assert lstsq_share(rows, kept, old) > 1 - 1e-9
    assert lstsq_share(rows, kept, refit) >= 0.95
    assert float((kept.T @ weakest).norm()) < 0.1  # the spurious read stays out
    shared = ReturnWeightedPCA(dims_rule="union_refit", controller_share=1.0)
    shared.fit(rows, controller_means=both)
    assert float((shared.components.double().T @ weakest).norm()) > 0.99
    assert shared.n_components > split.n_components
    # refit_share None is the shared rule; out of (0, 1] it is refused by name
    assert ReturnWeightedPCA(dims_rule="union_refit", controller_share=0.9).refit_share == 0.9
    with pytest.raises(ValueError, match="refit_share"):
        ReturnWeightedPCA(dims_rule="union_refit", refit_share=1.5)


def leading_count(reducer, eigenvectors: torch.Tensor) -> int:
    """How many of the reducer's first components are the batch's leading eigenvectors."""
    overlap = (reducer.components.double().T @ eigenvectors).abs().diagonal()
    return int((overlap > 1 - 1e-6).int().cumprod(0).sum())


@pytest.mark.parametrize("rule", ["union", "union_refit"])
def test_leading_share_keeps_leading_components_until_they_carry_that_share(rule):
    """reducer.leading_share: n is never below the fewest leading components whose span
    carries that share of the means (numpy's lstsq the oracle); union then adds at most a
    directions. Without it the threshold keeps only the walk, which carries < 0.5."""
    rows, means = regulator_batch()
    eigenvectors = reducers.sorted_eigh(reducers.sample_covariance(rows))[1]
    n_threshold = PCA(explained_variance=0.9).fit(rows).n_components
    shares = [lstsq_share(rows, eigenvectors[:, :n], means) for n in range(1, 17)]
    expected = next(n for n, share in enumerate(shares, 1) if share >= 0.5)
    assert expected > n_threshold
    controller = means if rule == "union" else torch.cat([means, means], 1)
    plain = PCA(dims_rule=rule, explained_variance=0.9).fit(rows, controller_means=controller)
    assert leading_count(plain, eigenvectors) == n_threshold
    floored = PCA(dims_rule=rule, explained_variance=0.9, leading_share=0.5)
    floored.fit(rows, controller_means=controller)
    assert leading_count(floored, eigenvectors) == expected
    assert expected <= floored.n_components <= expected + 2
    with pytest.raises(ValueError, match="leading_share"):
        PCA(dims_rule=rule, leading_share=0.0)


def test_a_refit_share_of_0_adds_no_refit_direction_and_the_floor_still_reads_the_refit():
    """union_refit with refit_share 0: the directions added carry the old controller only; a
    refit that reads what the old controller does not enters through leading_share alone."""
    rows, means = regulator_batch()
    eigenvectors = reducers.sorted_eigh(reducers.sample_covariance(rows))[1]
    idle = torch.zeros_like(means)  # the start controller (K = 0) reads nothing
    both = torch.cat([idle, means], 1)
    options = dict(dims_rule="union_refit", explained_variance=0.9, controller_share=0.95)
    n_threshold = PCA(explained_variance=0.9).fit(rows).n_components
    alone = PCA(**options, refit_share=0.0).fit(rows, controller_means=both)
    assert alone.n_components == n_threshold  # nothing to carry, no refit direction added
    floored = PCA(**options, refit_share=0.0, leading_share=0.5).fit(rows, controller_means=both)
    assert floored.n_components == leading_count(floored, eigenvectors) > n_threshold


def test_refit_gate_adds_the_refits_directions_only_where_the_threshold_cut_what_it_reads():
    """reducer.refit_gate: the refit's own directions enter at a refit where the threshold's
    leading n carry less than leading_share of it (the pendulum under its walks), and stay out
    where they carry more (a refit that mostly reads the leading components, with a small read
    of a direction of noise)."""
    rows, means = regulator_batch()
    centred = rows - rows.mean(0)
    eigenvectors = reducers.sorted_eigh(reducers.sample_covariance(rows))[1]
    options = dict(dims_rule="union_refit", explained_variance=0.9, controller_share=0.95)
    options.update(refit_share=1.0, leading_share=0.5, refit_gate=True)
    n_threshold = PCA(explained_variance=0.9).fit(rows).n_components
    idle = torch.zeros_like(means)
    cut = PCA(**options).fit(rows, controller_means=torch.cat([idle, means], 1))
    assert lstsq_share(rows, cut.components.double(), means) > 0.999  # carried in full
    assert cut.n_components > leading_count(cut, eigenvectors)  # by directions it added
    leading = centred @ eigenvectors[:, :2] @ torch.tensor([[1.0, 0.0], [0.0, 1.0]]).double()
    noise = centred @ eigenvectors[:, -3]
    noise = noise / noise.std() * leading.std(0).mean() * 0.2
    refit = leading + torch.stack([noise, -noise], 1)
    kept = PCA(**options).fit(rows, controller_means=torch.cat([leading, refit], 1))
    assert kept.n_components == n_threshold  # the gate stays shut: nothing added for the noise
    assert float((kept.components.double().T @ eigenvectors[:, -3]).norm()) < 1e-6
    ungated = PCA(**{**options, "refit_gate": False})
    ungated.fit(rows, controller_means=torch.cat([leading, refit], 1))
    assert float((ungated.components.double().T @ eigenvectors[:, -3]).norm()) > 0.99
    with pytest.raises(ValueError, match="refit_gate=true needs leading_share"):
        PCA(dims_rule="union_refit", refit_gate=True)


def test_refit_while_below_lets_the_refit_in_only_while_the_old_controller_reads_less():
    """reducer.refit_while_below: the refit adds its directions while the old controller's
    whitened means vary less than that fraction of the refit's (the K = 0 start reads
    nothing), and none once the old controller reads as much as the refit does."""
    rows, means = regulator_batch()
    options = dict(dims_rule="union_refit", explained_variance=0.9, controller_share=0.95)
    options.update(refit_share=1.0, refit_while_below=0.8)
    n_threshold = PCA(explained_variance=0.9).fit(rows).n_components
    idle = torch.zeros_like(means)
    start = PCA(**options).fit(rows, controller_means=torch.cat([idle, means], 1))
    assert start.n_components == n_threshold + 2
    assert lstsq_share(rows, start.components.double(), means) > 0.999
    eigenvectors = reducers.sorted_eigh(reducers.sample_covariance(rows))[1]
    centred = rows - rows.mean(0)
    old = centred @ eigenvectors[:, :2]  # read by the leading components: nothing to add
    refit = old + 0.3 * means / means.std(0)  # varies less than 1 / 0.8 times the old one
    later = PCA(**options).fit(rows, controller_means=torch.cat([old, refit], 1))
    assert later.n_components == n_threshold
    with pytest.raises(ValueError, match="refit_while_below"):
        PCA(**{**options, "refit_while_below": 0.0})


def test_both_refit_gates_let_the_refit_in_where_either_opens():
    """refit_gate with refit_while_below: at the K = 0 start the refit's directions enter even
    where the leading n carry most of it (refit_gate alone keeps them out); once the old
    controller reads as much, they enter only where the threshold cut what the refit reads."""
    rows, _ = regulator_batch()
    centred = rows - rows.mean(0)
    eigenvectors = reducers.sorted_eigh(reducers.sample_covariance(rows))[1]
    leading = centred @ eigenvectors[:, :2]
    noise = centred @ eigenvectors[:, -3]
    refit = leading + torch.stack([noise, -noise], 1) / noise.std() * leading.std(0).mean() * 0.2
    options = dict(dims_rule="union_refit", explained_variance=0.9, controller_share=0.95)
    options.update(refit_share=1.0, leading_share=0.5, refit_gate=True)
    n_threshold = PCA(explained_variance=0.9).fit(rows).n_components
    start = torch.cat([torch.zeros_like(leading), refit], 1)
    assert PCA(**options).fit(rows, controller_means=start).n_components == n_threshold
    both = PCA(**options, refit_while_below=0.8).fit(rows, controller_means=start)
    assert float((both.components.double().T @ eigenvectors[:, -3]).norm()) > 0.99
    later = PCA(**options, refit_while_below=0.8)
    later.fit(rows, controller_means=torch.cat([leading, refit], 1))
    assert later.n_components == n_threshold


def test_refit_reads_at_most_keeps_a_wild_refit_out_of_both_gates_but_not_the_starts():
    """reducer.refit_reads_at_most: a refit whose whitened means vary more than that multiple
    of an old controller that reads something opens neither gate, where both would open; at the
    K = 0 start, and where the refit reads about as much as the old one, the gates open."""
    rows, _ = regulator_batch()
    centred = rows - rows.mean(0)
    eigenvectors = reducers.sorted_eigh(reducers.sample_covariance(rows))[1]
    leading = centred @ eigenvectors[:, :2]
    noise = centred @ eigenvectors[:, -3]
    noise = noise / noise.std() * leading.std(0).mean()
    cut = leading + torch.stack([noise, -noise], 1)  # mostly outside the leading components
    options = dict(dims_rule="union_refit", explained_variance=0.9, controller_share=0.95)
    options.update(refit_share=1.0, leading_share=0.5, refit_gate=True, refit_while_below=0.8)
    n_threshold = PCA(explained_variance=0.9).fit(rows).n_components

    def noise_kept(reducer) -> float:
        return float((reducer.components.double().T @ eigenvectors[:, -3]).norm())

    start = torch.cat([torch.zeros_like(leading), cut], 1)
    bounded = PCA(**options, refit_reads_at_most=10.0).fit(rows, controller_means=start)
    assert noise_kept(bounded) > 0.99
    wild = torch.cat([leading, 10.0 * cut], 1)  # 100 times the old controller's spread
    assert noise_kept(PCA(**options).fit(rows, controller_means=wild)) > 0.99
    bounded = PCA(**options, refit_reads_at_most=10.0).fit(rows, controller_means=wild)
    assert bounded.n_components >= n_threshold and noise_kept(bounded) < 1e-6
    near = torch.cat([leading, cut], 1)  # 2 times: within the bound, the gate opens
    within = PCA(**options, refit_reads_at_most=10.0).fit(rows, controller_means=near)
    assert noise_kept(within) > 0.99
    with pytest.raises(ValueError, match="refit_reads_at_most"):
        PCA(**{**options, "refit_reads_at_most": 0.5})
    with pytest.raises(ValueError, match="refit_reads_at_most needs refit_gate"):
        PCA(dims_rule="union_refit", refit_reads_at_most=10.0)


def refit_one_step(reducer, head, seeds) -> None:
    """RefitStepper's refit (REPS, the trust region off) on one one-step batch per seed."""
    from rwdr.objectives import REPS
    from rwdr.refit import RefitStepper

    stepper = RefitStepper(REPS(epsilon=1.0), reducer, head, 1, {}, use_time_features=False)
    for seed in seeds:
        stepper._refit(one_step_batch(seed=seed))


@pytest.mark.parametrize("full", [False, True])
def test_full_until_controller_keeps_what_the_start_controller_cannot_protect(full):
    """The failure of ``union`` on InvertedPendulum-v5 with distractors, in small: the start
    controller reads nothing (K = 0), so at the first refit ``union`` is the threshold rule
    and drops x, which the reward reads; every later refit's controller cannot read x either.
    ``full_until_controller`` keeps all 6 directions at that refit; the controller then reads
    x, and from the second refit on ``union`` carries the direction it reads. Oracle: the
    reward's optimum, u = -5 x."""
    from rwdr.policies import LinearGaussianHead

    reducer = ReturnWeightedPCA(6, dims_rule="union", full_until_controller=full)
    head = LinearGaussianHead(6, 1)
    refit_one_step(reducer, head, [0])
    assert reducer.n_components == (6 if full else 5)
    refit_one_step(reducer, head, [1, 2])
    assert reducer.n_components == (6 if full else 5)  # full: the threshold's 5 + x's direction
    x_axis = torch.zeros(6, dtype=torch.float64)
    x_axis[0] = 1.0
    carried = float((reducer.components.double().T @ x_axis).norm())
    batch = one_step_batch(seed=3).squeeze(1)
    x, features = batch["observation"][:, :1], batch["observation"]
    error = (head(reducer(features))[0] + 5 * x).pow(2).mean().item()
    floor = (5 * x).pow(2).mean().item()  # a controller blind to x: the best is u = 0
    if full:
        assert carried > 0.99 and error < 0.2 * floor, (carried, error, floor)
    else:
        assert carried < 0.1 and error > 0.9 * floor, (carried, error, floor)


def test_controller_reads_nothing_only_when_its_means_are_constant():
    means = torch.full((100, 2), 3.0, dtype=torch.float64)
    assert reducers.controller_reads_nothing(means)
    means[0, 1] += 1e-3
    assert not reducers.controller_reads_nothing(means)


# -- union_refit's significance filter (reducer.refit_significance) ------------------------------


@pytest.mark.parametrize(("tail", "dof"), [(0.05, 1), (1e-6, 1), (1e-6, 3), (0.5, 10), (0.9, 2)])
def test_chi2_quantile_matches_scipy(tail, dof):
    from scipy.stats import chi2

    assert reducers.chi2_quantile(tail, dof) == pytest.approx(chi2.isf(tail, dof), rel=1e-9)


def heteroscedastic_batch(g, samples=1000, scales=(1.0, 2.0, 3.0, 4.0, 5.0), gain=None):
    """Independent features of distinct spread, two actions with noise that grows with |x_0|,
    positive uneven weights; the actions read x @ ``gain`` [d, 2] (none of it by default)."""
    x = torch.randn(samples, len(scales), generator=g, dtype=torch.float64)
    x = x * torch.tensor(scales, dtype=torch.float64)
    noise = torch.randn(samples, 2, generator=g, dtype=torch.float64) * (1.0 + x[:, :1].abs())
    y = 1.0 + noise + (x @ gain if gain is not None else 0.0)
    w = torch.empty(samples, dtype=torch.float64).exponential_(generator=g)
    return x, y, w


def test_significant_refit_rejects_irrelevant_directions_at_its_level():
    """Actions that read no feature: over 2,000 tests at level 0.05 the sandwich-variance Wald
    test calls about 5% of the directions significant (3 binomial standard deviations)."""
    g = torch.Generator().manual_seed(0)
    kept = [reducers.significant_refit(*heteroscedastic_batch(g), 0.0, 0.05)[1] for _ in range(400)]
    rate = sum(kept) / (400 * 5)
    assert abs(rate - 0.05) < 3 * (0.05 * 0.95 / 2000) ** 0.5, rate


def test_significant_refit_keeps_the_read_direction_and_only_it():
    """Actions that read x_2 alone, on features made exactly uncorrelated under the weights
    (so the eigenvectors are the axes): at 1e-6 the refit keeps one direction, and its means
    are the weighted least-squares fit on [1, x_2] (numpy's lstsq on the weighted rows)."""
    g = torch.Generator().manual_seed(1)
    x, _, w = heteroscedastic_batch(g)
    p = w / w.sum()
    centred = x - p @ x
    whitening = torch.linalg.cholesky((centred * p[:, None]).T @ centred)
    x = torch.linalg.solve_triangular(whitening, centred.T, upper=False).T
    x = x * torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0], dtype=torch.float64)
    noise = torch.randn(len(x), 2, generator=g, dtype=torch.float64) * (1.0 + x[:, :1].abs())
    y = 1.0 + x[:, 2:3] @ torch.tensor([[0.5, -0.3]], dtype=torch.float64) + noise
    means, kept = reducers.significant_refit(x, y, w, 0.0, 1e-6)
    assert kept == 1
    design = np.stack([np.ones(len(x)), x[:, 2].numpy()], 1)
    root = np.sqrt(w.numpy())[:, None]
    coefficients = np.linalg.lstsq(design * root, y.numpy() * root, rcond=None)[0]
    np.testing.assert_allclose(means.numpy(), design @ coefficients, rtol=1e-9, atol=1e-9)


def test_significant_refit_with_every_direction_kept_is_the_controllers_refit():
    """At a level that keeps every direction (and no ridge) the means are
    LinearGaussianHead.fit's, the refit union_refit uses without the filter."""
    from rwdr.policies import LinearGaussianHead

    g = torch.Generator().manual_seed(2)
    x, y, w = heteroscedastic_batch(g, gain=torch.randn(5, 2, generator=g, dtype=torch.float64))
    means, kept = reducers.significant_refit(x, y, w, 0.0, 1.0 - 1e-12)
    head = LinearGaussianHead(5, 2, ridge=0.0).double()
    head.fit(x, y, w)
    assert kept == 5
    torch.testing.assert_close(means, head(x)[0], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("level", [0.0, 1.0, -0.1, float("nan")])
def test_refit_significance_outside_the_open_unit_interval_is_refused(level):
    with pytest.raises(ValueError, match="refit_significance"):
        ReturnWeightedPCA(dims_rule="union_refit", refit_significance=level)


def test_standardised_reducers_pass_the_significance_level_on():
    """Gymnasium and contextual tasks wrap the reducer in Standardized; the refit reads the
    level from the wrapper (rwdr.refit), so a level the wrapper hid would silently turn the
    filter off."""
    inner = ReturnWeightedPCA(6, dims_rule="union_refit", refit_significance=1e-3)
    wrapped = reducers.Standardized(inner, torch.zeros(6), torch.ones(6))
    assert wrapped.refit_significance == 1e-3
    assert (
        reducers.Standardized(
            ReturnWeightedPCA(6), torch.zeros(6), torch.ones(6)
        ).refit_significance
        is None
    )


def test_cluster_robust_significance_counts_a_cluster_as_one_sample():
    """reducer.refit_significance_unit=episode: with each sample its own cluster the test is
    the HC0 one; with every sample repeated 20 times (a cluster of identical copies, each at a
    20th of the weight) it is the HC0 test of the original samples, where HC0 on the copies
    counts each copy as independent and keeps more directions."""
    g = torch.Generator().manual_seed(3)
    gain = torch.zeros(5, 2, dtype=torch.float64)
    gain[1] = torch.tensor([0.02, -0.01], dtype=torch.float64)  # a weak read
    x, y, w = heteroscedastic_batch(g, samples=300, gain=gain)
    ids = torch.arange(len(x))
    for level in (1e-2, 1e-4):
        plain = reducers.significant_refit(x, y, w, 0.0, level)
        single = reducers.significant_refit(x, y, w, 0.0, level, clusters=ids)
        torch.testing.assert_close(single[0], plain[0])
        assert single[1] == plain[1]
    copies = 20
    x20, y20 = x.repeat_interleave(copies, 0), y.repeat_interleave(copies, 0)
    w20, ids20 = w.repeat_interleave(copies, 0) / copies, ids.repeat_interleave(copies, 0)
    level = 1e-3
    original = reducers.significant_refit(x, y, w, 0.0, level)
    clustered = reducers.significant_refit(x20, y20, w20, 0.0, level, clusters=ids20)
    per_copy = reducers.significant_refit(x20, y20, w20, 0.0, level)
    assert clustered[1] == original[1] < per_copy[1]
    torch.testing.assert_close(clustered[0], original[0].repeat_interleave(copies, 0))


def test_episode_ids_number_the_contiguous_episodes_of_a_flat_batch():
    from rwdr.refit import episode_ids

    step = torch.tensor([0, 1, 2, 0, 1, 0, 0, 1])
    assert episode_ids(step).tolist() == [0, 0, 0, 1, 1, 2, 3, 3]
    assert episode_ids(step.reshape(-1, 1)).tolist() == [0, 0, 0, 1, 1, 2, 3, 3]


def test_significance_unit_is_checked_and_passed_on_by_standardized():
    with pytest.raises(ValueError, match="refit_significance_unit"):
        ReturnWeightedPCA(dims_rule="union_refit", refit_significance_unit="trajectory")
    inner = ReturnWeightedPCA(6, dims_rule="union_refit", refit_significance_unit="episode")
    wrapped = reducers.Standardized(inner, torch.zeros(6), torch.ones(6))
    assert wrapped.refit_significance_unit == "episode"


@pytest.mark.parametrize("unit", ["step", "episode"])
def test_the_refit_hands_the_significance_test_one_cluster_per_episode(unit, tmp_path, monkeypatch):
    """Through the trainer (rwdr.fit on the LQR): with refit_significance_unit=episode every
    refit's test gets the batch's episodes as clusters, one id per episode of the horizon's
    steps; with step it gets none."""
    import rwdr
    import rwdr.refit

    seen = []
    real = rwdr.refit.significant_refit

    def spy(features, actions, weights, ridge, p_value, clusters=None):
        seen.append(clusters)
        return real(features, actions, weights, ridge, p_value, clusters)

    monkeypatch.setattr(rwdr.refit, "significant_refit", spy)
    overrides = dict(
        reducer="rwpca",
        iterations=2,
        **{
            "reducer.dims_rule": "union_refit",
            "reducer.refit_significance": 1e-3,
            "reducer.refit_significance_unit": unit,
            "log.tensorboard": False,
        },
    )
    result = rwdr.fit("lqr", run_dir=tmp_path / "run", **overrides)
    assert len(seen) == 2
    rows = result.metrics
    for i, clusters in enumerate(seen, start=1):
        if unit == "step":
            assert clusters is None
        else:
            episodes = int(rows[i]["episodes"]) - int(rows[i - 1]["episodes"])  # cumulative
            counts = torch.bincount(clusters)
            assert counts.numel() == episodes
            assert bool((counts == counts[0]).all())  # the LQR's episodes all run the horizon


def driven_batch(seed: int = 0, episodes: int = 10, steps: int = 200, actions: int = 2):
    """Rows [N, 8] of two states the exploration noise drives (x' = 0.9 x + 0.1 eps) with six
    unit-step random walks, each restarted at 0 per episode: the walks carry nearly all the
    variance. Returns (rows, noise [N, a], episode ids [N])."""
    g = torch.Generator().manual_seed(seed)
    eps = torch.randn(episodes, steps, actions, generator=g, dtype=torch.float64)
    state = torch.zeros(episodes, steps, 2, dtype=torch.float64)
    for t in range(1, steps):
        state[:, t] = 0.9 * state[:, t - 1] + 0.1 * eps[:, t - 1, :2]
    walks = torch.randn(episodes, steps, 6, generator=g, dtype=torch.float64).cumsum(1)
    rows = torch.cat([state, walks], -1).reshape(-1, 8)
    ids = torch.arange(episodes).repeat_interleave(steps)
    return rows, eps.reshape(-1, actions), ids


def test_response_statistic_is_chi2_for_a_random_walk_and_large_for_a_driven_state():
    """reducer.response_significance's statistic: on a feature the actions do not move (here
    a random walk, strongly dependent across steps) it follows chi^2 with a = 2 degrees of
    freedom (scipy's, by a Kolmogorov-Smirnov test over 200 batches of 6 walks); on a driven
    state it is far beyond the 1e-6 quantile."""
    from scipy import stats

    g = torch.Generator().manual_seed(1)
    ids = torch.arange(4).repeat_interleave(100)  # 4 episodes of 100 steps
    identity = torch.eye(6, dtype=torch.float64)
    values = []
    for _ in range(200):
        walks = torch.randn(4, 100, 6, generator=g, dtype=torch.float64).cumsum(1)
        noise = torch.randn(400, 2, generator=g, dtype=torch.float64)
        values.append(reducers.response_statistics(walks.reshape(-1, 6), identity, noise, ids, 5))
    walk_statistics = torch.cat(values).numpy()
    assert stats.kstest(walk_statistics, stats.chi2(2).cdf).pvalue > 1e-3
    rows, noise, ids = driven_batch()
    identity = torch.eye(8, dtype=torch.float64)
    driven = reducers.response_statistics(rows, identity, noise, ids, 5)[:2]
    assert bool((driven > stats.chi2(2).isf(1e-6)).all())


def test_response_significance_keeps_the_driven_state_the_variance_ranking_drops():
    """With random walks taking the variance, the threshold keeps the walks only; with
    reducer.response_significance the driven state's two axes are kept too (whole), and no
    walk axis is added, for either reducer and any rule that runs without controller means."""
    rows, noise, ids = driven_batch()
    weights = torch.rand(rows.shape[0], generator=torch.Generator().manual_seed(3)) + 0.5

    def state_kept(reducer) -> torch.Tensor:  # squared norm of each axis in the subspace
        return reducer.components.double().pow(2).sum(1)

    plain = ReturnWeightedPCA(explained_variance=0.95).fit(rows, weights)
    assert float(state_kept(plain)[:2].max()) < 0.01
    for reducer in (
        ReturnWeightedPCA(explained_variance=0.95, response_significance=1e-6),
        PCA(explained_variance=0.95, dims_rule="monotone", response_significance=1e-6),
    ):
        reducer.fit(rows, weights, exploration_noise=noise, episodes=ids)
        kept = state_kept(reducer)
        assert bool((kept[:2] > 0.99).all())
        assert reducer.n_components == plain.n_components + 2
    capped = PCA(explained_variance=0.95, response_significance=1e-6, max_components=5)
    assert capped.fit(rows, exploration_noise=noise, episodes=ids).n_components == 5
    without = PCA(explained_variance=0.95, response_significance=1e-6).fit(rows)
    assert without.n_components == plain.n_components  # no noise given: the threshold alone
    with pytest.raises(ValueError, match="exploration_noise must be"):
        PCA(response_significance=1e-6).fit(rows, exploration_noise=noise[:-1], episodes=ids)
    with pytest.raises(ValueError, match="response_lags"):
        PCA(response_significance=1e-6, response_lags=0)


def test_the_refit_hands_the_response_test_the_sampled_exploration_noise(tmp_path, monkeypatch):
    """Through the trainer (rwdr.fit on the LQR, 2 iterations): every refit's response test
    gets one noise row per refitted step, whitened by the collecting controller's Sigma, so
    that they are standard normal (mean 0, covariance I within sampling error), and one
    episode id per episode of the horizon's steps."""
    import rwdr
    import rwdr.reducers.base

    seen = []
    real = rwdr.reducers.base.responsive_directions

    def spy(rows, directions, noise, episodes, *args):
        seen.append((noise, episodes))
        return real(rows, directions, noise, episodes, *args)

    monkeypatch.setattr(rwdr.reducers.base, "responsive_directions", spy)
    overrides = {"reducer.response_significance": 1e-6, "log.tensorboard": False}
    overrides["policy.init_std"] = 0.3  # so that noise not whitened by Sigma would fail
    result = rwdr.fit("lqr", reducer="rwpca", iterations=2, run_dir=tmp_path / "run", **overrides)
    assert len(seen) == 2
    for i, (noise, episodes) in enumerate(seen, start=1):
        count = noise.shape[0]
        assert abs(float(noise.mean())) < 4 / count**0.5
        covariance = torch.cov(noise.T.double())
        eye = torch.eye(noise.shape[1], dtype=torch.float64)
        assert float((covariance - eye).abs().max()) < 6 / count**0.5
        counts = torch.bincount(episodes)
        rows = result.metrics
        assert counts.numel() == int(rows[i]["episodes"]) - int(rows[i - 1]["episodes"])
        assert bool((counts == counts[0]).all())

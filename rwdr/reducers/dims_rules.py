"""The dimension rules: how many reduced features a refit keeps, and which directions outside
the leading components still carry the old controller (docs/method.md, "Dimension rules")."""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch
from torch import Tensor

from rwdr.linalg import as_float64, column_means, fix_signs, gram_matrix

# relative diagonal loading of the components' Gram matrix in controller_dims: components with
# no variance in the batch are zero columns, and the loading keeps the factor defined
CONTROLLER_GRAM_JITTER = 1e-12
# rows of [1, the kept features] the controller-rule LS solves are loaded by this much (relative
# to the largest diagonal entry) in controller_union_directions: near-constant pixels would
# otherwise turn round-off into large weights in the directions it adds
CONTROLLER_UNION_RIDGE = 1e-9
# full_until_controller: a controller whose whitened means vary by less than this (mean squared
# deviation over the batch, in units of its Sigma) reads no feature; the K = 0 start gives 0
IDLE_CONTROLLER_TOLERANCE = 1e-12
# chi2_quantile: halvings of the bracket (from [0, dof] or wider), far below float64's spacing
CHI2_BISECTIONS = 100
DIMS_RULES = (
    "threshold",
    "monotone",
    "controller",
    "share",
    "union",
    "union_refit",
    "hysteresis",
    "gradual",
)
# the rules that read the old controller's whitened means (``fit(..., controller_means=...)``)
CONTROLLER_DIMS_RULES = ("controller", "share", "union", "union_refit")
# union_refit: union whose controller means also hold the new weighted-ML controller fitted on
# the complete features (rwdr.refit), so a direction the start controller (K = 0) cannot
# protect still enters


def count_components(
    eigenvalues: Tensor, explained_variance: float, eigenvalue_tolerance: float
) -> int:
    """Smallest n whose leading eigenvalues explain ``explained_variance`` of the total.

    With ``explained_variance == 1`` it counts the eigenvalues above ``eigenvalue_tolerance``
    times the largest (round-off never counts as variance). Always at least 1.
    """
    total = eigenvalues.sum()
    if total <= 0:  # constant data or a single sample: no direction explains anything
        return 1
    if explained_variance >= 1.0:
        return max(1, int((eigenvalues > eigenvalue_tolerance * eigenvalues[0]).sum()))
    cumulative = torch.cumsum(eigenvalues, dim=0) / total
    return min(int((cumulative < explained_variance).sum()) + 1, eigenvalues.shape[0])


def explained_variance_ratios(eigenvalues: Tensor) -> Tensor:
    total = eigenvalues.sum()
    return eigenvalues / total if total > 0 else torch.zeros_like(eigenvalues)


def _carried_prefixes(rows: Tensor, components: Tensor, controller_means: Tensor):
    """(explained [d], total, N): the part of the centred whitened means' squared norm that
    ``[1, rows @ components[:, :n]]`` explains, for every prefix n (one Cholesky factor of the
    components' Gram matrix: forward substitution is Gram-Schmidt in the components' order),
    and their total squared norm."""
    centred = as_float64(rows) - column_means(rows)  # the constant column takes the means
    targets = controller_means.to(torch.float64)
    targets = targets - targets.mean(0)
    basis = components.to(torch.float64)
    gram = basis.T @ gram_matrix(centred) @ basis
    jitter = CONTROLLER_GRAM_JITTER * float(gram.diagonal().max().clamp_min(1e-300))
    factor, _ = torch.linalg.cholesky_ex(gram + jitter * torch.eye(gram.shape[0]).to(gram))
    coordinates = torch.linalg.solve_triangular(
        factor, basis.T @ (centred.T @ targets), upper=False
    )
    explained = coordinates.pow(2).sum(-1).cumsum(0)
    return explained, targets.pow(2).sum(), rows.shape[0]


def controller_dims(
    rows: Tensor, components: Tensor, controller_means: Tensor, tolerance: float
) -> int:
    """Smallest n whose leading ``components`` [d, d] still carry the controller (the rule
    ``dims_rule="controller"``, docs/method.md "Dimension rules").

    ``controller_means`` [N, a] are the controller's means on the states of ``rows`` [N, d],
    whitened by its Sigma. Regressed on ``[1, rows @ components[:, :n]]`` (what a controller on
    the n reduced features can express), their residual r costs the KL
    ``0.5 mean_i |r_i|^2``; the n returned is the smallest whose KL is within ``tolerance``
    (``d`` if none is). All prefixes come from one Cholesky factor of the components' Gram
    matrix: forward substitution is Gram-Schmidt in the components' order.
    """
    explained, total, count = _carried_prefixes(rows, components, controller_means)
    kl = 0.5 * (total - explained) / count
    within = (kl <= tolerance).nonzero()
    return int(within[0]) + 1 if within.numel() else components.shape[1]


def carried_shares(rows: Tensor, components: Tensor, controller_means: Tensor) -> Tensor:
    """[d]: for each n, the share of the controller's mean variance over the batch that
    ``[1, rows @ components[:, :n]]`` carries (the R^2 of the whitened means regressed on the
    n leading reduced features; ``dims_rule="share"``). Unchanged when Sigma is scaled: the
    whitened means scale, their share does not. All ones when the means do not vary."""
    explained, total, _ = _carried_prefixes(rows, components, controller_means)
    if total <= 0:
        return torch.ones_like(explained)
    return (explained / total).clamp(max=1.0)


def controller_share_dims(
    rows: Tensor, components: Tensor, controller_means: Tensor, share: float
) -> int:
    """Smallest n whose leading ``components`` carry at least ``share`` of the controller's
    whitened mean variance over the batch (``dims_rule="share"``; ``d`` if none does)."""
    within = (carried_shares(rows, components, controller_means) >= share).nonzero()
    return int(within[0]) + 1 if within.numel() else components.shape[1]


def controller_union_directions(
    rows: Tensor,
    eigenvectors: Tensor,
    n: int,
    controller_means: Tensor,
    share: float,
    max_extra: int | None = None,
) -> Tensor:
    """[d, e] orthonormal directions outside the n leading ``eigenvectors`` [d, d] that the
    controller still reads (``dims_rule="union"``, docs/method.md "Dimension rules"), the fewest
    (e <= a, the action dimension) with which ``[1, rows @ [T_n, extra]]`` carries ``share`` of
    the controller's whitened mean variance; [d, 0] when the n leading ones already do.

    The complement's coordinates are first made uncorrelated with the kept ones on the batch
    (a Schur complement of the Gram matrix), the residual of the whitened means is regressed on
    them (ridge ``CONTROLLER_UNION_RIDGE``), and the fitted residual's principal directions are
    taken in the order of what they explain: with all of them the old controller's mean map is
    expressible in the new features, so the trust region's start is feasible.
    """
    d = eigenvectors.shape[1]
    basis = eigenvectors.to(torch.float64)
    empty = basis.new_zeros(basis.shape[0], 0)
    if n >= d or (max_extra is not None and max_extra < 1):
        return empty
    centred = as_float64(rows) - column_means(rows)
    targets = controller_means.to(torch.float64)
    targets = targets - targets.mean(0)
    total = targets.pow(2).sum()
    if total <= 0:
        return empty
    gram = basis.T @ gram_matrix(centred) @ basis  # in the eigenbasis
    cross = basis.T @ (centred.T @ targets)  # [d, a]
    ridge = CONTROLLER_UNION_RIDGE * float(gram.diagonal().max().clamp_min(1e-300))
    eye = torch.eye(d, dtype=gram.dtype, device=gram.device)
    loaded = gram + ridge * eye
    kept, rest = slice(0, n), slice(n, d)
    a_kk, a_kr, a_rr = loaded[kept, kept], loaded[kept, rest], loaded[rest, rest]
    solved = torch.linalg.solve(a_kk, torch.cat([a_kr, cross[kept]], 1))
    explained_kept = (cross[kept] * solved[:, a_kr.shape[1] :]).sum()
    if explained_kept >= share * total:
        return empty
    schur = a_rr - a_kr.T @ solved[:, : a_kr.shape[1]]
    residual = cross[rest] - a_kr.T @ solved[:, a_kr.shape[1] :]  # [d - n, a]
    coefficients = torch.linalg.solve(schur, residual)  # [d - n, a]
    gains = coefficients.T @ residual  # [a, a], what each combination adds
    gains = (gains + gains.T) / 2
    values, vectors = torch.linalg.eigh(gains)
    values, vectors = values.flip(0).clamp(min=0.0), vectors.flip(1)
    reached = explained_kept + values.cumsum(0) >= share * total
    useful = values > CONTROLLER_GRAM_JITTER * total
    count = int(reached.nonzero()[0]) + 1 if reached.any() else int(useful.sum())
    count = min(count, int(useful.sum()))
    if max_extra is not None:
        count = min(count, max_extra)
    if count < 1:
        return empty
    directions = basis[:, rest] @ (coefficients @ vectors[:, :count])  # [d, count]
    directions = directions - basis[:, kept] @ (basis[:, kept].T @ directions)
    orthonormal, _ = torch.linalg.qr(directions)
    return fix_signs(orthonormal)


@functools.lru_cache(maxsize=64)  # every refit asks for the same level and dof
def chi2_quantile(upper_tail: float, dof: int) -> float:
    """x with P(chi^2_dof > x) = ``upper_tail``, by bisection on the regularised upper
    incomplete gamma function (no scipy in the package; the tests check it against scipy)."""
    half_dof = torch.tensor(dof / 2.0, dtype=torch.float64)

    def tail(x: float) -> float:
        return float(torch.special.gammaincc(half_dof, torch.tensor(x / 2.0, dtype=torch.float64)))

    low, high = 0.0, float(dof)
    while tail(high) > upper_tail:
        low, high = high, 2.0 * high
    for _ in range(CHI2_BISECTIONS):
        middle = (low + high) / 2.0
        low, high = (middle, high) if tail(middle) > upper_tail else (low, middle)
    return (low + high) / 2.0


class SignificantDirections(NamedTuple):
    """The weighted least squares of targets on features in the eigenbasis of the features'
    weighted covariance, and which directions' coefficients are significant
    (:func:`significant_directions`)."""

    x_mean: Tensor  # [d] the weighted mean of the features
    y_mean: Tensor  # [a] the weighted mean of the targets
    eigenvectors: Tensor  # [d, d]
    z: Tensor  # [N, d] the centred features in the eigenbasis (0 where without variance)
    coefficients: Tensor  # [d, a]
    significant: Tensor  # [d] bool


def significant_directions(
    features: Tensor,
    targets: Tensor,
    weights: Tensor,
    ridge: float,
    p_value: float,
    clusters: Tensor | None = None,
) -> SignificantDirections:
    """The test :func:`significant_refit` makes, with its pieces (float64): the weighted
    least squares of ``targets`` [N, a] on ``features`` [N, d] direction by direction in the
    eigenbasis of the features' weighted covariance, and each direction's Wald test at level
    ``p_value`` (HC0, or cluster-robust with ``clusters``)."""
    x, y = as_float64(features), as_float64(targets)
    w = as_float64(weights)
    w = w / w.sum()
    x_mean, y_mean = w @ x, w @ y
    xc, yc = x - x_mean, y - y_mean
    covariance = (xc * w[:, None]).T @ xc
    loading = ridge * covariance.trace() / (covariance.shape[0] + 1)
    eigenvalues, eigenvectors = torch.linalg.eigh(covariance)
    # directions without variance in the batch (round-off) are never significant
    varied = eigenvalues > CONTROLLER_GRAM_JITTER * eigenvalues.max().clamp_min(0.0)
    eigenvalues = torch.where(varied, eigenvalues.clamp_min(0.0) + loading, 1.0)
    z = (xc @ eigenvectors) * varied
    coefficients = (z * w[:, None]).T @ yc / eigenvalues[:, None]  # [d, a]
    residuals = yc - z @ coefficients
    if clusters is None:
        variance = (w[:, None].square() * z.square()).T @ residuals.square()
    else:  # the scores summed within each cluster: [G, d, a]
        ids = torch.unique(clusters.reshape(-1), return_inverse=True)[1].to(x.device)
        scores = (w[:, None] * z)[:, :, None] * residuals[:, None, :]
        summed = scores.new_zeros(int(ids.max()) + 1, *scores.shape[1:]).index_add_(0, ids, scores)
        variance = summed.square().sum(0)
    variance = variance / eigenvalues[:, None].square()
    statistic = coefficients.square().div(variance.clamp_min(torch.finfo(x.dtype).tiny)).sum(1)
    significant = varied & (statistic > chi2_quantile(p_value, y.shape[1]))
    return SignificantDirections(x_mean, y_mean, eigenvectors, z, coefficients, significant)


def significant_refit(
    features: Tensor,
    actions: Tensor,
    weights: Tensor,
    ridge: float,
    p_value: float,
    clusters: Tensor | None = None,
) -> tuple[Tensor, int]:
    """The weighted least-squares refit of ``actions`` [N, a] on ``features`` [N, d] restricted
    to the directions whose coefficients differ from 0 at level ``p_value``
    (``reducer.refit_significance``, docs/method.md "Dimension rules"): ([N, a] its means, the
    number of directions kept).

    The directions are the eigenvectors of the weighted covariance of the features, in which
    the normal equations are diagonal; each direction's coefficients [a] are tested together
    (Wald, chi^2 with a degrees of freedom) with the heteroscedasticity-robust sandwich variance
    ``sum_i w_i^2 z_ij^2 r_i^2 / lambda_j^2`` (HC0; ``w`` normalised, ``r`` the refit's
    residuals): every sample counts as independent, which the steps of one episode are not.
    With ``clusters`` [N] (integer ids, e.g. each step's episode) the variance is the
    cluster-robust one, ``sum_g (sum_{i in g} w_i z_ij r_i)^2 / lambda_j^2`` (CR0): a cluster
    counts as one independent sample. ``ridge`` is the controller's relative ridge
    (rwdr.policies.head)."""
    fit = significant_directions(features, actions, weights, ridge, p_value, clusters)
    means = fit.y_mean + fit.z @ (fit.coefficients * fit.significant[:, None])
    return means.to(actions.dtype), int(fit.significant.sum())


def response_statistics(
    rows: Tensor, directions: Tensor, noise: Tensor, episodes: Tensor, lags: int
) -> Tensor:
    """[r]: how strongly the batch's features along each of ``directions`` [d, r] respond to
    the exploration noise (``reducer.response_significance``, docs/method.md "Dimension
    rules"). ``noise`` [N, a] is each step's whitened exploration noise
    ``L^-1 (a_t - mu(x_t))`` under the controller that collected the batch, ``episodes`` [N]
    each step's episode (contiguous, steps in time order).

    Per direction, y_t is the sum of its centred coordinate over the next ``lags`` steps of the
    same episode; the statistic is ``sum_a (sum_t eps_ta y~_t)^2 / sum_t y~_t^2`` (y~ = y
    centred). A feature the actions do not move (a distractor of any process, a random walk
    included) is independent of every eps_t, so given its path the statistic is exactly chi^2
    with a degrees of freedom: the test needs no independence between steps."""
    centred = as_float64(rows) - column_means(rows)
    z = centred @ directions.to(torch.float64)  # [N, r]
    count = z.shape[0]
    index = torch.arange(count, device=z.device)
    ids = episodes.reshape(-1).to(z.device)
    last = torch.bincount(ids).cumsum(0) - 1  # each episode's last step
    upper = torch.minimum(index + lags, last[ids])
    later = upper > index  # a step with at least one later step in its episode
    summed = torch.cat([z.new_zeros(1, z.shape[1]), z.cumsum(0)])
    ahead = (summed[upper + 1] - summed[index + 1])[later]
    ahead = ahead - ahead.mean(0)
    eps = noise.to(torch.float64)[later]
    spread = ahead.pow(2).sum(0)
    cross = eps.T @ ahead  # [a, r]
    varied = spread > CONTROLLER_GRAM_JITTER * spread.max().clamp_min(1e-300)
    statistics = cross.pow(2).sum(0) / torch.where(varied, spread, 1.0)
    return torch.where(varied, statistics, 0.0)


def responsive_directions(
    rows: Tensor,
    directions: Tensor,
    noise: Tensor,
    episodes: Tensor,
    lags: int,
    p_value: float,
    max_count: int | None = None,
) -> Tensor:
    """[d, e]: the columns of ``directions`` [d, r] whose response to the exploration noise
    differs from 0 at level ``p_value`` (:func:`response_statistics`, chi^2 with a degrees of
    freedom), strongest first, at most ``max_count`` of them."""
    statistics = response_statistics(rows, directions, noise, episodes, lags)
    significant = statistics > chi2_quantile(p_value, noise.shape[1])
    order = torch.argsort(statistics, descending=True, stable=True)
    chosen = order[significant[order]]
    if max_count is not None:
        chosen = chosen[: max(max_count, 0)]
    return directions[:, chosen]


def basis_around(eigenvectors: Tensor, n: int, extra: Tensor) -> Tensor:
    """[d, d] orthonormal: the n leading ``eigenvectors``, then ``extra`` [d, e] (orthonormal,
    orthogonal to them, as :func:`controller_union_directions` returns), then an orthonormal
    basis of what is left; for a second union step with ``n + e`` directions kept."""
    if extra.shape[1] == 0:
        return eigenvectors
    rest = eigenvectors[:, n:].to(torch.float64)
    inside = rest.T @ extra.to(torch.float64)  # [d - n, e]: extra in the rest's coordinates
    complete, _ = torch.linalg.qr(inside, mode="complete")
    left = rest @ complete[:, extra.shape[1] :]
    return torch.cat([eigenvectors[:, :n].to(left), extra.to(left), left], 1).to(eigenvectors)


def mean_spread(controller_means: Tensor) -> float:
    """The whitened means' [N, a] variance over the batch, summed over the a actions."""
    targets = controller_means.to(torch.float64)
    return float((targets - targets.mean(0)).pow(2).sum(-1).mean())


def split_controller_means(controller_means: Tensor) -> tuple[Tensor, Tensor]:
    """``union_refit``'s means [N, 2a] as (the old controller's [N, a], the new refit's)."""
    a = controller_means.shape[1] // 2
    return controller_means[:, :a], controller_means[:, a:]


def controller_reads_nothing(controller_means: Tensor) -> bool:
    """Whether the controller's whitened means [N, a] are constant over the batch (within
    ``IDLE_CONTROLLER_TOLERANCE``): it reads no feature, so a controller rule has nothing to
    protect (``full_until_controller``, docs/method.md "Dimension rules")."""
    return mean_spread(controller_means) <= IDLE_CONTROLLER_TOLERANCE

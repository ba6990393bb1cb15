"""The PCA family: PCA of each batch, return-weighted PCA (the paper) and PCA fitted once."""

from __future__ import annotations

import torch
from torch import Tensor

from rwdr.linalg import column_means
from rwdr.ranges import check_value
from rwdr.reducers.base import (
    WEIGHTING,
    _EigenReducer,
    row_weighted_covariance,
    sample_covariance,
    streamed_covariance,
    weighted_covariance,
    weighted_mean,
)

# --------------------------------------------------------------------------------------------
# PCA family.
# --------------------------------------------------------------------------------------------


class PCA(_EigenReducer):
    """Uniform-weight PCA of the batch, refit at every call (``reducer=pca``).

    Equals scikit-learn's ``PCA`` (components up to sign, explained variance, and the n it
    picks for ``n_components=explained_variance``). ``weights`` and ``returns`` are checked
    but ignored. mu is the batch mean.

    >>> import torch
    >>> from rwdr.reducers import PCA
    >>> _ = torch.manual_seed(0)
    >>> phi = torch.randn(200, 2) @ torch.randn(2, 6)     # 2 latent dims in 6 features
    >>> PCA(explained_variance=0.99).fit(phi).n_components
    2
    """

    def _covariance_and_mean(self, rows: Tensor, weights: Tensor | None):
        return sample_covariance(rows), rows.mean(dim=0)


class ReturnWeightedPCA(_EigenReducer):
    """Return-weighted PCA (rwPCA, paper Sec. III-B, ``reducer=rwpca``).

    ``weighting="rows"`` (the paper): eigenproblem Cov(D Phi) T = lambda T, D = diag(d), i.e.
    the unbiased covariance of the rows d_i * phi_i. mu is the plain batch mean of Phi, so the
    batch's reduced features are centred and uniform weights give PCA exactly. Note that
    Cov(D Phi) depends on where the origin of phi lies: with peaked weights it approaches
    the second moment of the high-weight rows about the origin.

    ``weighting="cov"``: the weighted covariance sum_i d_i (phi_i - mu_d)(phi_i - mu_d)^T /
    sum_i d_i with mu = mu_d = sum_i d_i phi_i / sum_i d_i, the weighted mean.

    Either is invariant to the scale of d (weights are rescaled to mean 1 first).
    phi~(x) = T_n^T (phi(x) - mu); n by the explained-variance rule (see ``dims_rule``).

    Args:
        n_features: m; ``None`` = taken from the first fit.
        explained_variance: fraction in (0, 1] of the (weighted) variance kept.
        weighting: ``"rows"`` or ``"cov"``.
        dims_rule: ``"threshold"`` (plain rule), ``"monotone"`` (n never falls below the
            previous fit's n), ``"controller"`` (n never below what carries the controller
            whose whitened means ``fit`` gets as ``controller_means``; see ``controller_dims``),
            ``"share"`` (n never below what carries ``controller_share`` of their variance),
            ``"union"`` (the threshold's n components plus the fewest directions the
            controller still reads; ``controller_union_directions``), ``"hysteresis"`` (n
            falls only after ``dims_patience`` refits in a row asked for fewer) or
            ``"gradual"`` (n falls by at most one per refit); docs/method.md "Dimension rules".
        controller_kl: the KL (nats) within which ``"controller"`` must carry it.
        controller_share: the share of the controller's whitened mean variance over the batch
            that ``"share"`` and ``"union"`` keep.
        dims_patience: ``"hysteresis"``'s refits in a row.
        full_until_controller: with a rule that reads the controller, keep every direction
            while the controller's means are constant over the batch (it reads no feature,
            as the K = 0 start): the first refit does not reduce.
        refit_share: ``"union_refit"``: the share of the new refit's whitened mean
            variance kept, after ``controller_share`` of the old controller's (``None``: the
            two together at ``controller_share``).
        refit_significance: ``"union_refit"``: the new refit keeps only the directions whose
            coefficients differ from 0 at this level (rwdr.reducers.significant_refit;
            ``None``: every direction).
        refit_significance_unit: ``"step"`` (each sample independent, HC0) or ``"episode"``
            (the steps of an episode as one cluster, cluster-robust): what
            ``refit_significance``'s test counts as one independent sample.
        fall_patience: ``"union"`` and ``"union_refit"``: the threshold's n falls only after
            this many refits in a row asked for fewer, and then to the most of them asked for
            (1: at once; ``"hysteresis"``'s own patience is ``dims_patience``).
        leading_share: ``"union"`` and ``"union_refit"``: n is never below the fewest leading
            components that carry this share of the controller means given to :meth:`fit`
            (``union_refit``: the old controller's and the new refit's together; ``None``: no
            floor; docs/method.md "Dimension rules").
        refit_gate: ``"union_refit"`` with ``leading_share``: the new refit adds directions of
            its own only at a fit where the threshold's n leading components carry less than
            ``leading_share`` of it.
        refit_while_below: ``"union_refit"``: the new refit adds directions of its own only
            while the old controller's whitened means vary less than this fraction of the
            refit's (``None``: always); with ``refit_gate``, where either gate opens.
        refit_reads_at_most: ``"union_refit"`` with a gate: neither gate opens where the new
            refit's whitened means vary more than this multiple of the old controller's, once
            that reads something (``None``: no bound).
        response_significance: any rule: the directions outside the kept ones along which the
            features respond to the exploration noise at this level are kept too
            (rwdr.reducers.responsive_directions; ``None``: off). Needs ``fit``'s
            ``exploration_noise`` and ``episodes`` (step-based tasks pass them).
        response_lags: the steps ahead whose response that test sums.
        max_components: upper bound on n (``None`` = m).
        eigenvalue_tolerance: eigenvalues below this fraction of the largest count as zero
            when ``explained_variance == 1``.

    >>> import torch
    >>> from rwdr.reducers import ReturnWeightedPCA
    >>> _ = torch.manual_seed(0)
    >>> phi = torch.randn(500, 3) @ torch.randn(3, 20)    # 3 latent dims in 20 features
    >>> d = torch.rand(500)                                # sample weights, any scale
    >>> reducer = ReturnWeightedPCA(explained_variance=0.99).fit(phi, d)
    >>> isinstance(reducer, ReturnWeightedPCA), reducer.n_features, reducer.n_components
    (True, 20, 3)
    >>> reducer(phi).shape
    torch.Size([500, 3])
    """

    def __init__(
        self,
        n_features: int | None = None,
        explained_variance: float = 0.99,
        weighting: str = "rows",
        dims_rule: str = "threshold",
        max_components: int | None = None,
        eigenvalue_tolerance: float = 1e-10,
        controller_kl: float = 0.1,
        controller_share: float = 0.95,
        dims_patience: int = 3,
        full_until_controller: bool = False,
        refit_share: float | None = None,
        refit_significance: float | None = None,
        fall_patience: int = 1,
        refit_significance_unit: str = "step",
        leading_share: float | None = None,
        refit_gate: bool = False,
        refit_while_below: float | None = None,
        refit_reads_at_most: float | None = None,
        response_significance: float | None = None,
        response_lags: int = 5,
    ):
        super().__init__(
            n_features,
            explained_variance,
            dims_rule,
            max_components,
            eigenvalue_tolerance,
            controller_kl=controller_kl,
            controller_share=controller_share,
            dims_patience=dims_patience,
            full_until_controller=full_until_controller,
            refit_share=refit_share,
            refit_significance=refit_significance,
            fall_patience=fall_patience,
            leading_share=leading_share,
            refit_gate=refit_gate,
            refit_while_below=refit_while_below,
            refit_reads_at_most=refit_reads_at_most,
            response_significance=response_significance,
            response_lags=response_lags,
            refit_significance_unit=refit_significance_unit,
        )
        self.weighting = check_value(WEIGHTING, "weighting", weighting)

    @property
    def _fit_needs_float64(self) -> bool:  # D Phi is made in float64 from any float dtype
        return self.weighting != "rows" or self._has_nonlinear_lift

    def _covariance_and_mean(self, rows: Tensor, weights: Tensor | None):
        if self.weighting == "rows":
            return row_weighted_covariance(rows, weights), column_means(rows)
        mean = weighted_mean(rows, weights)
        return weighted_covariance(rows, weights, mean), mean

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, weighting={self.weighting}"


class PrePCA(PCA):
    """PCA fitted once, then frozen (``reducer=pre_pca``: paper, on samples of the initial
    random controller).

    The first ``fit`` (or an explicit :meth:`pretrain`) fits; later ``fit`` calls return
    ``self`` unchanged. The frozen state is the ``fitted`` buffer, so it survives state_dict.

    >>> import torch
    >>> from rwdr.reducers import PrePCA
    >>> reducer = PrePCA(n_features=5).pretrain(torch.randn(100, 5))
    >>> before = reducer.components.clone()
    >>> bool(torch.equal(reducer.fit(torch.randn(100, 5) * 7).components, before))
    True
    """

    def pretrain(self, features: Tensor) -> PrePCA:
        """Fit on ``features`` now (even when already fitted) and freeze."""
        return super().fit(features)

    @torch.no_grad()
    def pretrain_streamed(self, chunks) -> PrePCA:
        """:meth:`pretrain` on the rows of an iterable of [n_i, m] chunks, never holding them
        all (see :func:`streamed_covariance`); equal to :meth:`pretrain` on their concatenation
        up to float rounding."""
        covariance, mean, _ = streamed_covariance(chunks, self.n_features)
        return self._fit_moments(covariance, mean)

    def fit(
        self,
        features: Tensor,
        weights: Tensor | None = None,
        returns: Tensor | None = None,
        controller_means: Tensor | None = None,
        **responses,
    ):
        if bool(self.fitted):
            return self
        return super().fit(features, weights, returns, controller_means, **responses)

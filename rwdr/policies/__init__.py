"""Linear-Gaussian controller pi(u | phi~(x)) = N(k + K phi~(x), Sigma) and its TensorDict policy.

docs/method.md, "Controller" (paper Sec. III; mips ``GaussianLinearDiag``/``GaussianLinearFull``):

* :class:`LinearGaussianHead` holds ``k`` [a], ``K`` [a, n] and ``scale_tril`` [a, a] (the Cholesky
  factor of Sigma; kept diagonal for ``covariance="diag"``) as *buffers*: REPS refits them in
  closed form (:meth:`LinearGaussianHead.fit`), no gradient optimiser ever touches them.
  The number of features ``n`` follows the reducer: ``fit`` replaces the buffers with new shapes
  and ``load_state_dict`` resizes them to the stored ``n``.
* :func:`gaussian_kl` and :func:`controller_kl` give the closed-form KL used by the stopping rule
  (docs/method.md, Algorithm 1 step 7), also between controllers that read features of
  different dimension.
* :func:`make_policy` chains reducer -> head -> sampler into one
  :class:`LinearGaussianPolicy` (a :class:`~tensordict.nn.TensorDictModuleBase`) that samples
  under ``ExplorationType.RANDOM`` (its default) and returns ``loc`` under ``DETERMINISTIC``.

Actions are never clipped here, neither by the fit nor by the policy: the environment clips them
to its action space (docs/method.md, "Controller").

Modules: ``head`` (the head and its weighted least squares), ``kl`` (the KLs), ``policy`` (the
TensorDict policy); this package re-exports them.
"""

from rwdr.policies.head import (
    COVARIANCE_TYPES,
    RELATIVE_EIGENVALUE_FLOOR,
    LinearGaussianHead,
    weighted_ridge_least_squares,
)
from rwdr.policies.kl import controller_kl, gaussian_kl
from rwdr.policies.policy import LinearGaussianPolicy, make_policy

__all__ = [
    "COVARIANCE_TYPES",
    "RELATIVE_EIGENVALUE_FLOOR",
    "LinearGaussianHead",
    "LinearGaussianPolicy",
    "controller_kl",
    "gaussian_kl",
    "make_policy",
    "weighted_ridge_least_squares",
]

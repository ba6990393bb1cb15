"""Discrete dynamic motor primitives (DMPs) for the tetherball arm, batched numpy.

The formulation is exactly that of ``movement_primitives.dmp.DMP`` 0.9.1 (Fabisch; after
Ijspeert et al. 2013, Neural Computation 25(2), Eq. 2.1) without smooth scaling, coupling terms
or a tracking controller, so that with the same weights, start, goal, execution time, ``dt`` and
``n_weights_per_dim = n_basis`` :meth:`DMP.rollout` reproduces its ``open_loop()`` (default
integrator ``"rk4-cython"``, identical to its ``"rk4"``) and :meth:`DMP.imitate` its
``imitate()``. That package is a test oracle only; this module does not import it.

Per joint j, with execution time ``tau`` and time t in [0, tau]:

* Canonical system (phase, closed form): ``z(t) = exp(-alpha_z t / tau)``, with
  ``alpha_z = -ln(0.01)`` by default so that ``z(tau) = 0.01`` (``canonical_system_alpha(0.01,
  ...)`` in ``DMP._init_forcing_term``).
* Basis: ``n_basis`` Gaussians in phase, centres ``c_b = exp(-alpha_z b / (n_basis - 1))``
  (equally spaced in time, first at z = 1, last at z(tau)); widths
  ``h_b = -ln(0.8) / (c_{b+1} - c_b)^2`` (neighbours overlap at 0.8), last width = previous one.
* Forcing term: ``f_j(z) = z * sum_b w_jb psi_b(z) / sum_b psi_b(z)``,
  ``psi_b(z) = exp(-h_b (z - c_b)^2)``.
* Transformation system: ``ydd = (alpha_y (beta_y (g - y) - tau yd) + f(z)) / tau^2`` with
  ``alpha_y = 25`` and ``beta_y = alpha_y / 4 = 6.25`` (critical damping; the package's
  defaults, Ijspeert et al. 2013).
* Integration (the package's ``dmp_step_rk4``, Runge-Kutta-Nystroem), from ``t_{i-1}`` to
  ``t_i``, ``dt_i = t_i - t_{i-1}``, ``a(y, yd, z)`` the acceleration above::

      K0 = a(y, yd, z(t_i))
      K1 = a(y + dt/2 yd, yd + dt/2 K0, z(t_i + dt/2))
      K2 = a(y + dt/2 (yd + dt/2 K0), yd + dt/2 K1, z(t_i + dt/2))
      K3 = a(y + dt (yd + dt/2 K1), yd + dt K2, z(t_i + dt))
      y  <- y + dt (yd + dt/6 (K0 + K1 + K2));   yd <- yd + dt/6 (K0 + 2 K1 + 2 K2 + K3)

  Note the package evaluates the phase at ``t_i, t_i + dt/2, t_i + dt`` (one step ahead of
  textbook RK4, which would use ``t_{i-1}``); this is reproduced on purpose. The rollout starts
  at rest: ``y(0) = start``, ``yd(0) = 0``.
* Imitation (``dmp_imitate`` / ``determine_forces``, ``allow_final_velocity=False``):
  ``yd = gradient(y) / gradient(t)`` with ``yd[-1] = 0``, ``ydd = gradient(yd) / gradient(t)``
  with ``ydd[-1] = 0``; target forces ``F = tau^2 ydd - alpha_y (beta_y (g - y) - tau yd)``;
  design matrix ``X[b, i] = z_i psi_b(z_i) / sum_b' psi_b'(z_i)``; weights per joint
  ``w = pinv(X X^T + lambda I) X F`` (ridge regression).

Time grid: ``times = dt * arange(n_steps)`` with ``n_steps = execution_time / dt + 1``; the
execution time must be an integer multiple of ``dt`` (checked). This equals the package's
``arange(0, execution_time + dt, dt)`` whenever that does not overshoot by float rounding.

Weights are laid out joint-major: ``weights.reshape(n_joints, n_basis)[j, b] = w_jb`` (the
package's ``get_weights()`` / ``set_weights()`` layout).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["DMP"]

_OVERLAP = 0.8  # value at which neighbouring basis functions meet (package default)
_FINAL_PHASE = 0.01  # phase at t = execution_time (package default)


def _positive_finite(value: float, name: str) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return value


class DMP:
    """Batched discrete DMP over ``n_joints`` joints with ``n_basis`` weights per joint.

    Args:
        n_joints: number of joints J (independent transformation systems).
        n_basis: basis functions per joint (>= 2).
        execution_time: tau in seconds, an integer multiple of ``dt``.
        dt: time between output points (also the integration step, as in the package).
        alpha_y: spring-damper gain (default 25, package default).
        beta_y: spring-damper gain (default ``alpha_y / 4``, critical damping).
        alpha_z: canonical system decay (default ``-ln(0.01)``: phase 0.01 at ``tau``).

    Example:
        >>> dmp = DMP(n_joints=2, n_basis=6, execution_time=1.0, dt=0.01)
        >>> y, yd = dmp.rollout(np.zeros(dmp.n_params), np.zeros(2), np.ones(2))
        >>> y.shape, yd.shape
        ((101, 2), (101, 2))
    """

    def __init__(
        self,
        n_joints: int = 4,
        n_basis: int = 6,
        execution_time: float = 1.0,
        dt: float = 0.01,
        alpha_y: float = 25.0,
        beta_y: float | None = None,
        alpha_z: float | None = None,
    ) -> None:
        if int(n_joints) != n_joints or n_joints < 1:
            raise ValueError(f"n_joints must be an integer >= 1, got {n_joints!r}")
        if int(n_basis) != n_basis or n_basis < 2:
            raise ValueError(f"n_basis must be an integer >= 2, got {n_basis!r}")
        self.n_joints = int(n_joints)
        self.n_basis = int(n_basis)
        self.execution_time = _positive_finite(execution_time, "execution_time")
        self.dt = _positive_finite(dt, "dt")
        ratio = self.execution_time / self.dt
        if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio):
            raise ValueError(
                f"execution_time must be an integer multiple of dt, got execution_time="
                f"{self.execution_time!r}, dt={self.dt!r}"
            )
        self.alpha_y = _positive_finite(alpha_y, "alpha_y")
        self.beta_y = _positive_finite(self.alpha_y / 4.0 if beta_y is None else beta_y, "beta_y")
        self.alpha_z = _positive_finite(
            -math.log(_FINAL_PHASE) if alpha_z is None else alpha_z, "alpha_z"
        )

        self.n_params = self.n_joints * self.n_basis
        self.n_steps = int(round(ratio)) + 1
        self.times = self.dt * np.arange(self.n_steps, dtype=np.float64)

        # Basis (package ForcingTerm._init_rbfs with start_t = 0, goal_t = tau).
        step = self.execution_time / (self.n_basis - 1)
        self.centers = np.array([self.phase(b * step) for b in range(self.n_basis)])
        widths = np.empty(self.n_basis)
        widths[:-1] = -math.log(_OVERLAP) / np.diff(self.centers) ** 2
        widths[-1] = widths[-2]
        self.widths = widths

    def __repr__(self) -> str:
        return (
            f"DMP(n_joints={self.n_joints}, n_basis={self.n_basis}, execution_time="
            f"{self.execution_time}, dt={self.dt}, alpha_y={self.alpha_y}, beta_y={self.beta_y}, "
            f"alpha_z={self.alpha_z})"
        )

    # ----------------------------------------------------------------------------- pieces
    def phase(self, t: np.ndarray | float) -> np.ndarray:
        """Canonical system ``z(t) = exp(-alpha_z t / tau)`` (not clipped beyond ``tau``)."""
        return np.exp(-self.alpha_z * np.asarray(t, dtype=np.float64) / self.execution_time)

    def basis(self, z: np.ndarray | float) -> np.ndarray:
        """Phase-scaled normalised basis ``z psi_b(z) / sum psi(z)``: [..., n_basis]."""
        z = np.asarray(z, dtype=np.float64)[..., None]
        psi = np.exp(-self.widths * (z - self.centers) ** 2)
        return z * psi / psi.sum(axis=-1, keepdims=True)

    def _acceleration(self, y, yd, goal, force):
        tau = self.execution_time
        return (self.alpha_y * (self.beta_y * (goal - y) - tau * yd) + force) / tau**2

    # ----------------------------------------------------------------------------- checks
    def _array(self, value, name: str, shape_1: tuple[int, ...]) -> tuple[np.ndarray, bool]:
        """Float64 copy of ``value``, shape ``shape_1`` or ``(B,) + shape_1``: (array, batched)."""
        expected = ", ".join(str(s) for s in shape_1)
        try:
            arr = np.array(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"{name} must be a float array of shape [{expected}] or [B, {expected}]: {exc}"
            ) from None
        if arr.shape == shape_1:
            batched = False
        elif arr.ndim == len(shape_1) + 1 and arr.shape[1:] == shape_1 and arr.shape[0] >= 1:
            batched = True
        else:
            raise ValueError(
                f"{name} must have shape [{expected}] or [B, {expected}], got {list(arr.shape)}"
            )
        if not np.isfinite(arr).all():
            raise ValueError(f"{name} must be finite (shape [{expected}] or [B, {expected}])")
        return arr, batched

    # ---------------------------------------------------------------------------- rollout
    def rollout(self, weights, start, goal) -> tuple[np.ndarray, np.ndarray]:
        """Open-loop rollout on :attr:`times`, starting at rest at ``start``.

        Args:
            weights: [B, n_params] or [n_params], joint-major.
            start, goal: [B, J] or [J]. Unbatched arguments are broadcast over a batched one.

        Returns:
            positions, velocities: [B, n_steps, J] float64 (``[n_steps, J]`` when no argument
            is batched); row 0 is ``start`` with zero velocity.

        Raises:
            ValueError: on a wrong shape, non-finite values, or batch sizes that disagree.
        """
        w, w_b = self._array(weights, "weights", (self.n_params,))
        y0, s_b = self._array(start, "start", (self.n_joints,))
        g, g_b = self._array(goal, "goal", (self.n_joints,))
        sizes = {a.shape[0] for a, b in ((w, w_b), (y0, s_b), (g, g_b)) if b}
        if len(sizes) > 1:
            raise ValueError(
                f"batch sizes of weights, start and goal disagree: {sorted(sizes)} "
                f"(expected [B, {self.n_params}], [B, {self.n_joints}], [B, {self.n_joints}])"
            )
        batched = bool(sizes)
        n_batch = sizes.pop() if batched else 1
        J = self.n_joints
        w = np.broadcast_to(w.reshape(-1, J, self.n_basis), (n_batch, J, self.n_basis))
        y = np.array(np.broadcast_to(y0.reshape(-1, J), (n_batch, J)))
        g = np.broadcast_to(g.reshape(-1, J), (n_batch, J))
        yd = np.zeros_like(y)

        # Forcing terms at the phases the package uses for step i: t_i, t_i + dt/2, t_i + dt.
        t_now, t_prev = self.times[1:], self.times[:-1]
        step = t_now - t_prev
        stage_t = np.stack([t_now, t_now + 0.5 * step, t_now + step], axis=1)  # [n-1, 3]
        basis = self.basis(self.phase(stage_t))  # [n-1, 3, n_basis]
        forces = np.einsum("skb,njb->sknj", basis, w)  # [n-1, 3, B, J]

        positions = np.empty((n_batch, self.n_steps, J))
        velocities = np.empty((n_batch, self.n_steps, J))
        positions[:, 0], velocities[:, 0] = y, yd
        acc = self._acceleration
        for i in range(self.n_steps - 1):
            h, h2 = step[i], 0.5 * step[i]
            f0, f1, f2 = forces[i]
            k0 = acc(y, yd, g, f0)
            c1 = yd + h2 * k0
            k1 = acc(y + h2 * yd, c1, g, f1)
            c2 = yd + h2 * k1
            k2 = acc(y + h2 * c1, c2, g, f1)
            c3 = yd + h * k2
            k3 = acc(y + h * c2, c3, g, f2)
            y = y + h * (yd + h / 6.0 * (k0 + k1 + k2))
            yd = yd + h / 6.0 * (k0 + 2.0 * k1 + 2.0 * k2 + k3)
            positions[:, i + 1], velocities[:, i + 1] = y, yd
        if not batched:
            return positions[0], velocities[0]
        return positions, velocities

    # ---------------------------------------------------------------------------- imitate
    def imitate(self, positions, start=None, goal=None, regularization: float = 1e-10):
        """Weights whose forcing term reproduces a demonstration sampled on :attr:`times`.

        Args:
            positions: [n_steps, J] (or [B, n_steps, J]) demonstrated joint positions.
            start: [J] (or [B, J]); default ``positions[..., 0, :]``. Without smooth scaling the
                start does not enter the target forces (as in the package); it is validated only.
            goal: [J] (or [B, J]); default ``positions[..., -1, :]``.
            regularization: ridge coefficient lambda >= 0 of the weight regression.

        Returns:
            weights [n_params] (or [B, n_params]), joint-major.
        """
        shape = (self.n_steps, self.n_joints)
        Y, batched = self._array(positions, "positions", shape)
        Y = Y.reshape(-1, *shape)  # [B, n, J]
        n_batch = Y.shape[0]
        reg = float(regularization)
        if not (math.isfinite(reg) and reg >= 0.0):
            raise ValueError(f"regularization must be a finite number >= 0, got {reg!r}")
        ends = {}
        for name, value, default in (("start", start, Y[:, 0]), ("goal", goal, Y[:, -1])):
            if value is None:
                ends[name] = default
                continue
            arr, b = self._array(value, name, (self.n_joints,))
            if b != batched or (b and arr.shape[0] != n_batch):
                want = f"[{n_batch}, {self.n_joints}]" if batched else f"[{self.n_joints}]"
                raise ValueError(
                    f"{name} must have shape {want} to match positions, got {list(arr.shape)}"
                )
            ends[name] = np.broadcast_to(arr.reshape(-1, self.n_joints), (n_batch, self.n_joints))
        g = ends["goal"][:, None, :]

        T = self.times
        tau = T[-1] - T[0]
        DT = np.gradient(T)[None, :, None]
        Yd = np.gradient(Y, axis=1) / DT
        Yd[:, -1] = 0.0
        Ydd = np.gradient(Yd, axis=1) / DT
        Ydd[:, -1] = 0.0
        F = tau**2 * Ydd - self.alpha_y * (self.beta_y * (g - Y) - Yd * tau)  # [B, n, J]

        # Package: ForcingTerm(goal_t=T[-1], start_t=T[0]).design_matrix(T).
        Z = np.exp(-self.alpha_z * (T - T[0]) / tau)
        X = self.basis(Z).T  # [n_basis, n_steps]
        solve = np.linalg.pinv(X @ X.T + reg * np.eye(self.n_basis)) @ X  # [n_basis, n_steps]
        W = np.einsum("bi,nij->njb", solve, F)  # [B, J, n_basis]
        W = W.reshape(n_batch, self.n_params)
        return W if batched else W[0]

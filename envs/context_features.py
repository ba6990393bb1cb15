"""Context bases of a contextual controller (tetherball): ``task.context_features``.

The controller's mean is linear in its features, ``theta = k + K phi(s)``. ``linear`` (the
default) is the 20-variable context itself. The richer bases append a nonlinear block to it,
as contextual policy-search libraries offer (bolero's C-REPS: linear, affine, quadratic, cubic):

* ``quadratic``: the products ``z_i z_j`` (i <= j) of the standardised context
  ``z = (s - loc) / scale``: 20 + 210 = 230 features;
* ``rbf``: ``exp(-|z - c_k|^2 / (2 h^2))`` for ``RBF_CENTRES`` centres ``c_k`` (standardised
  start contexts), ``h`` the median distance between centres: 20 + 100 = 120 features.

Each block is standardised on its own terms: the linear block stays in the context's units (the
trainer's ``task.standardize`` standardises every column, as before), the nonlinear blocks are
built from ``z``, so that they do not depend on the context's units (metres, radians, m/s).
``loc``, ``scale`` and the centres come from ``BASIS_SAMPLES`` start contexts drawn with
``BASIS_SEED``: the basis is the task's, the same for every run seed and for train and evaluation.

With ``task.context_distractors=K`` the context is the 20 variables and K opponent-state
distractors (rwdr.envs.tetherball.opponent): the bases take all 20 + K as the context, as they
would a user's features (quadratic: 20 + K + (20 + K)(21 + K) / 2 columns).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BASIS_SAMPLES", "BASIS_SEED", "CONTEXT_FEATURES", "RBF_CENTRES", "ContextBasis"]

CONTEXT_FEATURES = ("linear", "quadratic", "rbf")  # task.context_features
BASIS_SAMPLES = 2000
BASIS_SEED = 0x7E7B_A115  # the basis' own start contexts (not a run's stream)
RBF_CENTRES = 100
MIN_STD = 1e-6  # relative: a context with no spread keeps scale 1 (rwdr.reducers' rule)


@dataclass(frozen=True)
class ContextBasis:
    """``phi(s)`` [B, dim] of contexts [B, m]; :meth:`from_sample` builds one."""

    kind: str
    loc: np.ndarray  # [m]
    scale: np.ndarray  # [m]
    centres: np.ndarray | None = None  # [C, m], standardised (rbf)
    bandwidth: float = 1.0  # rbf

    @classmethod
    def from_sample(cls, kind: str, sample: np.ndarray) -> ContextBasis:
        """The basis ``kind`` with ``loc``, ``scale`` (and centres) from ``sample`` [N, m]."""
        if kind not in CONTEXT_FEATURES:
            raise ValueError(f"context features must be one of {CONTEXT_FEATURES}; got {kind!r}")
        sample = np.asarray(sample, dtype=np.float64)
        loc, std = sample.mean(0), sample.std(0)
        scale = np.where(std > MIN_STD * max(std.max(), 1e-300), std, 1.0)
        if kind != "rbf":
            return cls(kind, loc, scale)
        centres = (sample[:RBF_CENTRES] - loc) / scale
        gaps = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
        bandwidth = float(np.median(gaps[np.triu_indices(len(centres), 1)]))
        return cls(kind, loc, scale, centres, bandwidth if bandwidth > 0 else 1.0)

    @classmethod
    def for_simulator(cls, kind: str, simulator, distractors: int = 0) -> ContextBasis:
        """The task's basis: from ``BASIS_SAMPLES`` start contexts of ``simulator``
        (:meth:`TetherballSimulator.reset_batch` with ``BASIS_SEED``), with ``distractors``
        opponent variables appended (``task.context_distractors``; their first turn, drawn with
        ``BASIS_SEED`` on their own stream): the basis treats them as context like any other."""
        if kind not in CONTEXT_FEATURES:
            raise ValueError(f"context features must be one of {CONTEXT_FEATURES}; got {kind!r}")
        if kind == "linear":  # nothing to draw
            m = simulator.context_dim + distractors
            return cls(kind, np.zeros(m), np.ones(m))
        contexts, _, _ = simulator.reset_batch(np.random.default_rng(BASIS_SEED), BASIS_SAMPLES)
        if distractors:
            from rwdr.envs.tetherball.opponent import OpponentState

            opponent = OpponentState(BASIS_SAMPLES, distractors, BASIS_SEED).values()
            contexts = np.concatenate([contexts, opponent], axis=1)
        return cls.from_sample(kind, contexts)

    @property
    def n_contexts(self) -> int:
        return self.loc.shape[0]

    @property
    def blocks(self) -> dict[str, slice]:
        """The columns of each block: ``linear`` first, then the nonlinear one."""
        m = self.n_contexts
        out = {"linear": slice(0, m)}
        if self.kind == "quadratic":
            out["quadratic"] = slice(m, m + m * (m + 1) // 2)
        elif self.kind == "rbf":
            out["rbf"] = slice(m, m + len(self.centres))
        return out

    @property
    def dim(self) -> int:
        return max(block.stop for block in self.blocks.values())

    def __call__(self, contexts: np.ndarray) -> np.ndarray:
        s = np.asarray(contexts, dtype=np.float64)
        if s.ndim != 2 or s.shape[1] != self.n_contexts:
            raise ValueError(f"contexts must have shape [B, {self.n_contexts}], got {s.shape}")
        if self.kind == "linear":
            return s
        z = (s - self.loc) / self.scale
        if self.kind == "quadratic":
            i, j = np.triu_indices(self.n_contexts)
            extra = z[:, i] * z[:, j]
        else:
            distance = ((z[:, None, :] - self.centres[None]) ** 2).sum(-1)
            extra = np.exp(-distance / (2.0 * self.bandwidth**2))
        return np.concatenate([s, extra], axis=1)

"""The controller as one TensorDict module: observation -> reducer -> head -> action."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase
from tensordict.nn.probabilistic import interaction_type
from torch import nn
from torchrl.modules import IndependentNormal

from rwdr.policies.head import LinearGaussianHead

_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))


def diagonal_normal_log_prob(
    value: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor
) -> torch.Tensor:
    """``IndependentNormal(loc, scale).log_prob(value)``, the same operations in the same order
    (torch's ``Normal.log_prob``, summed over the last dim as ``Independent`` sums it), so the
    same floats, without building the distribution at every collected step (about 15 us of a
    Gymnasium step's, docs/benchmarks.md item 9). Unlike the distribution's argument checks, a
    non-finite ``loc`` gives a non-finite log-prob instead of an error here: the batch check
    after the collection names it."""
    var = scale**2
    return (-((value - loc) ** 2) / (2 * var) - scale.log() - _LOG_SQRT_2PI).sum(-1)


def _owned_tensors(module: nn.Module, out: list) -> None:
    """Every buffer and parameter of ``module`` and its submodules (None entries too), appended
    to ``out``: what ``buffers()`` and ``parameters()`` hold, read from the modules' dicts,
    which costs a tenth of their named walk (read at every step of a Collector)."""
    out.extend(module._buffers.values())
    out.extend(module._parameters.values())
    for child in module._modules.values():
        if child is not None:
            _owned_tensors(child, out)


class LinearGaussianPolicy(TensorDictModuleBase):
    """observation -> ``reducer`` -> ``head`` -> (loc, scale) -> action, in one TensorDict module.

    What a ``ProbabilisticTensorDictSequential`` of the three steps computes, with the same
    distribution (:class:`torchrl.modules.IndependentNormal` for diag,
    :class:`torch.distributions.MultivariateNormal` for full) and the same draws, in a single
    ``forward``: at B = 25 the sequence added ~0.4 ms of TensorDict plumbing per call (three
    module dispatches, and a ``TensorDict.from_any`` per output that searches ``sys.path`` for
    pandas) to the controller's ~0.1 ms of arithmetic, on each of the 1000 steps of a batch.

    * Under ``ExplorationType.RANDOM`` (also when none is set) the action is ``dist.rsample()``;
      under any other interaction type it is ``dist.mean`` (= ``loc``: a Gaussian's mean, mode
      and median coincide).
    * Writes ``"loc"``, the scale (``head.scale_key``), the action and, with
      ``return_log_prob``, ``f"{action_key}_log_prob"`` into the input tensordict and returns
      it. The reduced features are never written: their width changes whenever the reducer's
      does, and a TorchRL ``Collector`` preallocates its buffers from the first batch.
    * When the reducer is affine (``reducer.affine_map()``: PCA, rwPCA, pre-PCA, CMI, none), the
      mean is computed as ``phi @ M + c`` with ``M = A K^T`` and ``c = b K^T + k`` composed in
      float64 and cached until a buffer of the reducer or the head is replaced or changed in
      place: one [m, a] product per step instead of the [m, n] projection (a pixelworld batch
      spent ~0.15 s of ~1 s in the projection and its float32 cast of the components). The
      result equals ``head(reducer(phi))`` up to float rounding. Other reducers (kernel rwPCA)
      take the two modules in turn. ``get_dist`` always does.
    * Inside :meth:`fixed` (a Collector's rollout: nothing refits the controller mid-batch) the
      map and the scale row are read once, not checked against the buffers at every step, and
      the outputs are written without TensorDict's checks: same values, bit for bit.
    """

    def __init__(
        self,
        reducer: nn.Module,
        head: LinearGaussianHead,
        observation_key: str = "observation",
        action_key: str = "action",
        return_log_prob: bool = True,
    ) -> None:
        super().__init__()
        self.reducer = reducer
        self.head = head
        self.observation_key = observation_key
        self.action_key = action_key
        self.log_prob_key = f"{action_key}_log_prob" if return_log_prob else None
        self.in_keys = [observation_key]
        self.out_keys = ["loc", head.scale_key, action_key]
        if return_log_prob:
            self.out_keys.append(self.log_prob_key)
        self._mean_map_cache: tuple | None = None
        # (M, c, scale row or L) while fixed (see fixed()); None: checked at every call
        self._fixed: tuple | None = None

    @contextlib.contextmanager
    def fixed(self) -> Iterator[None]:
        """Within, the controller and the reducer are taken as fixed: the composed mean map and
        the scale are read once on entry, not checked against the buffers at every call (a
        quarter of the call's cost at B = 10). For a rollout that nothing refits during
        (``rwdr.builders.RolloutCollector``); refitting inside is not seen until it ends."""
        mapping = self._mean_map()
        previous = self._fixed
        if mapping is not None:
            tril = self.head.scale_tril
            self._fixed = (*mapping, tril.diagonal() if self.head.is_diagonal else tril)
        try:
            yield
        finally:
            self._fixed = previous

    def _mean_map_inputs(self) -> tuple[tuple[torch.Tensor, ...], tuple]:
        reducer = self.reducer
        owned: list = []
        _owned_tensors(reducer, owned)
        tensors = (*(t for t in owned if t is not None), self.head.k, self.head.K)
        try:
            versions = tuple(t._version for t in tensors)
        except RuntimeError:  # inference tensors keep no version counter: never cache
            versions = None
        sizes = (getattr(reducer, "n_features", None), getattr(reducer, "n_components", None))
        return tensors, (sizes, versions)

    def _mean_map(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(M [m, a], c [a])`` with ``loc = phi @ M + c``, or ``None`` (reducer not affine)."""
        tensors, signature = self._mean_map_inputs()
        cached = self._mean_map_cache
        if (
            cached is not None
            and signature[1] is not None
            and cached[1] == signature
            and all(a is b for a, b in zip(cached[0], tensors, strict=True))
        ):
            return cached[2]
        affine = getattr(self.reducer, "affine_map", None)
        mapping = affine() if affine is not None else None
        if mapping is not None:
            A, b = mapping
            K, k = self.head.K, self.head.k
            K64 = K.to(torch.float64)
            M = (A.to(device=K.device, dtype=torch.float64) @ K64.T).to(K.dtype)
            c = b.to(device=K.device, dtype=torch.float64) @ K64.T + k.to(torch.float64)
            mapping = (M, c.to(k.dtype))
        self._mean_map_cache = (tensors, signature, mapping)
        return mapping

    def _loc_and_scale(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        fixed = self._fixed
        if (
            fixed is not None
            and observation.ndim == 2
            and observation.shape[-1] == fixed[0].shape[0]
            and observation.is_floating_point()
        ):
            M, c, scale = fixed
            loc = torch.addmm(c, observation.to(M.dtype), M)
            # head.scale_for's expand and copy, of the scale read on entry
            if scale.ndim == 1:
                return loc, scale.expand_as(loc).clone()
            return loc, scale.expand(*loc.shape, scale.shape[-1]).clone()
        mapping = self._mean_map()
        if (
            mapping is None
            or not observation.is_floating_point()
            or observation.shape[-1] != mapping[0].shape[0]
        ):  # the modules in turn (their errors name a wrong width)
            return self.head(self.reducer(observation))
        M, c = mapping
        loc = (
            torch.addmm(c, observation.to(M.dtype), M)
            if observation.ndim == 2
            else (observation.to(M.dtype) @ M + c)
        )
        return loc, self.head.scale_for(loc)

    def _distribution(self, loc: torch.Tensor, scale: torch.Tensor):
        if self.head.is_diagonal:
            return IndependentNormal(loc, scale)
        return torch.distributions.MultivariateNormal(loc, scale_tril=scale)

    def get_dist(self, tensordict: TensorDictBase) -> torch.distributions.Distribution:
        """pi(. | phi~(x)) for the observations in ``tensordict`` (which is not modified)."""
        return self._distribution(*self.head(self.reducer(tensordict.get(self.observation_key))))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loc, scale = self._loc_and_scale(tensordict.get(self.observation_key))
        random = interaction_type() in (None, InteractionType.RANDOM)
        diagonal = self.head.is_diagonal
        dist = None
        if not random:
            action = loc  # the mean of either distribution
        elif diagonal:
            # Normal.rsample's own draw, without building the distribution every step
            action = loc + torch.empty_like(loc).normal_() * scale
        else:
            dist = self._distribution(loc, scale)
            action = dist.rsample()
        outputs = [("loc", loc), ("scale" if diagonal else "scale_tril", scale)]
        outputs.append((self.action_key, action))
        if self.log_prob_key is not None:
            if diagonal:
                log_prob = diagonal_normal_log_prob(action, loc, scale)
            else:
                log_prob = (dist or self._distribution(loc, scale)).log_prob(action)
            outputs.append((self.log_prob_key, log_prob))
        if self._fixed is not None and type(tensordict) is TensorDict:
            # unchecked: each output has the observation's leading dims, device and no names
            for key, value in outputs:
                tensordict._set_str(key, value, validated=True, inplace=False, non_blocking=False)
        else:
            for key, value in outputs:
                tensordict.set(key, value)
        return tensordict


def make_policy(
    reducer: nn.Module,
    head: LinearGaussianHead,
    observation_key: str = "observation",
    features_key: str = "features",
    action_key: str = "action",
    return_log_prob: bool = True,
) -> LinearGaussianPolicy:
    """The stochastic policy observation -> phi~ -> (loc, scale) -> action, as a TensorDict module.

    ``observation_key`` -> ``reducer`` -> phi~ -> ``head`` -> ``"loc"`` and ``head.scale_key``
    (``"scale"`` = std for diag, ``"scale_tril"`` for full) -> sampler
    (:class:`torchrl.modules.IndependentNormal` or :class:`torch.distributions.MultivariateNormal`)
    -> ``action_key`` (and ``f"{action_key}_log_prob"`` if ``return_log_prob``); see
    :class:`LinearGaussianPolicy`.

    * Default interaction type RANDOM (samples); under
      ``set_exploration_type(ExplorationType.DETERMINISTIC)`` the action equals ``loc``.
    * Only the fixed-shape keys ``"loc"``, the scale, the action and its log-prob are written into
      the tensordict, never the features (``features_key`` is accepted for compatibility and
      unused): their width changes whenever the reducer's dimension does, and a TorchRL
      ``Collector`` preallocates its buffers from the first batch. Reducer and head are held by
      reference, so refitting them (even with new buffer shapes) shows in the next collected
      batch with no deep copy and no ``update_policy_weights_()`` as long as the collector does
      not move the policy to another device. ``policy.get_dist(td)`` leaves ``td`` unchanged.
    * Actions are not clipped: the environment clips them to its action space.

    Example:
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> policy = make_policy(nn.Identity(), LinearGaussianHead(3, 2))
        >>> td = policy(TensorDict(observation=torch.randn(7, 3), batch_size=[7]))
        >>> sorted(td.keys())
        ['action', 'action_log_prob', 'loc', 'observation', 'scale']
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     td = policy(TensorDict(observation=torch.randn(7, 3), batch_size=[7]))
        >>> bool((td["action"] == td["loc"]).all())
        True
    """
    del features_key  # the features are never written (see above)
    return LinearGaussianPolicy(reducer, head, observation_key, action_key, return_log_prob)

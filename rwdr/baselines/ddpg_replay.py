"""DDPG's replay: a uniform ``TensorDictReplayBuffer`` per trial, pixel observations stored as
exact int8 codes (the overview is :mod:`rwdr.baselines.ddpg`'s docstring)."""

from __future__ import annotations

import torch
from omegaconf import DictConfig
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer, TensorSpec
from torchrl.envs import DTypeCastTransform

from rwdr.config import ConfigError

OBSERVATION_KEYS = ("observation", ("next", "observation"))
# Pixelworld's image codes (conf/task/pixelworld.yaml): integers in the int8 range make its
# noise-free observations exactly representable in one byte a pixel.
PIXELWORLD_CODES = ("background_value", "wall_value", "agent_value", "goal_value", "coin_value")


class CompactObservations(DTypeCastTransform):
    """Replay-buffer transform: ``observation`` and ``("next", "observation")`` are stored as int8
    (``inv``, on ``extend``) and read back as float32 (forward, on ``sample``).

    Every write is checked to round-trip bit for bit (float32 -> int8 -> float32, so NaN, -0.0,
    fractions and values outside [-128, 127] all fail): data that would lose anything raises a
    one-line :class:`~rwdr.config.ConfigError` instead of being stored.
    """

    def __init__(self):
        keys = list(OBSERVATION_KEYS)
        super().__init__(torch.int8, torch.float32, in_keys=keys, in_keys_inv=keys)

    def _inv_apply_transform(self, observation: torch.Tensor) -> torch.Tensor:
        compact = observation.to(self.dtype_in)
        if observation.dtype == self.dtype_out:
            lost = compact.to(self.dtype_out).view(torch.int32) != observation.view(torch.int32)
            if not lost.any():
                return compact
            example = f"{observation[lost][0].item():g}"
        else:
            example = f"dtype {observation.dtype}"
        raise ConfigError(
            "baseline.compact_observations: the observations are not exact int8 codes "
            f"(e.g. {example}); set baseline.compact_observations=false to store them as float32"
        )


def integer_image_codes(task: DictConfig) -> bool:
    """Whether the task declares integer observations: pixelworld without pixel noise or
    distractor features, every image code an integer (its observations are then those codes
    and nothing else)."""
    if task.name != "pixelworld" or task.pixel_noise != 0 or task.distractors.dims != 0:
        return False
    return all(float(task[key]).is_integer() for key in PIXELWORLD_CODES)


def compacts_observations(
    baseline: DictConfig, task: DictConfig, observation_spec: TensorSpec
) -> bool:
    """``baseline.compact_observations``: ``true`` / ``false`` as set; ``auto`` compacts when the
    task declares integer observations (:func:`integer_image_codes`) and the env's observation
    spec is bounded within the int8 range. Either way each write is checked exactly."""
    setting = str(baseline.compact_observations).lower()
    if setting != "auto":
        return setting == "true"
    if not integer_image_codes(task) or not isinstance(observation_spec, Bounded):
        return False
    int8 = torch.iinfo(torch.int8)
    low, high = observation_spec.space.low, observation_spec.space.high
    return bool(low.min() >= int8.min and high.max() <= int8.max)


def make_replay_buffer(
    baseline: DictConfig, capacity: int, device: torch.device, seed: int, compact: bool = False
) -> TensorDictReplayBuffer:
    """Uniform replay of flat transitions; ``capacity`` = min(buffer_size, transitions a run can
    add), which changes nothing but the memory the storage reserves. ``compact``: store the
    observations as int8 (:class:`CompactObservations`; see :func:`compacts_observations`)."""
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(capacity, device=device),
        batch_size=baseline.batch_size,
        generator=torch.Generator().manual_seed(seed),
        transform=CompactObservations() if compact else None,
    )


def bytes_per_transition(buffer: TensorDictReplayBuffer) -> int:
    """Bytes one stored transition takes, in the dtypes the storage holds (not yet empty)."""
    return buffer.storage[0].bytes()

"""Spec pieces shared by rwdr's batched TorchRL envs."""

from dataclasses import fields

import torch
from torchrl.data import Composite, Unbounded


def dataclass_kwargs(cls, values) -> dict:
    """The entries of a dict-like (e.g. a Hydra node) that are fields of dataclass ``cls``."""
    names = {f.name for f in fields(cls)}
    return {k: v for k, v in dict(values).items() if k in names}


def flag_spec(batch_size: torch.Size, device) -> Unbounded:
    """A per-row boolean [B, 1] entry (done flags, per-step events)."""
    return Unbounded(shape=(*batch_size, 1), dtype=torch.bool, device=device)


def done_spec(batch_size: torch.Size, device) -> Composite:
    """done, terminated and truncated, each [B, 1] bool."""
    return Composite(
        done=flag_spec(batch_size, device),
        terminated=flag_spec(batch_size, device),
        truncated=flag_spec(batch_size, device),
        shape=batch_size,
        device=device,
    )


def seed_blocks(seed, batch: int) -> list[tuple[int | None, int]]:
    """The (seed, rows) blocks of a batched env seeded with ``seed``.

    An int (or None) seeds all ``batch`` rows as one block. A sequence of K seeds splits the rows
    into K equal blocks, block k seeded exactly as an env of ``batch // K`` rows seeded with
    ``seed[k]``: K trials run in lockstep in one env, each on its own random streams
    (docs/method.md, "Trials in lockstep").
    """
    if seed is None or isinstance(seed, int):
        return [(seed, batch)]
    seeds = [int(s) for s in seed]
    if not seeds or batch % len(seeds):
        raise ValueError(f"{batch} rows do not split into {len(seeds)} equal seed blocks")
    return [(s, batch // len(seeds)) for s in seeds]

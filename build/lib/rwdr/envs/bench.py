"""Steps per second of batched pixelworld against Gymnasium's SyncVectorEnv of the single env.

``python -m rwdr.envs.bench [--batch 1 25 1000] [--seconds 2] [--repeats 3]`` prints a markdown table.
Both sides step random in-box actions and reset finished rows; a "step" is one env transition,
so a vector step of B envs counts B. Each cell is the median over ``--repeats`` timed windows.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
import torch

import rwdr.envs  # noqa: F401  (registers rwdr/PixelWorld-v0)
from rwdr.envs.pixelworld import PixelWorldEnv


def _timed(step_once, batch: int, seconds: float, repeats: int) -> float:
    step_once()  # warm-up
    rates = []
    for _ in range(repeats):
        steps, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            step_once()
            steps += 1
        rates.append(steps * batch / (time.perf_counter() - start))
    return statistics.median(rates)


def torchrl_rate(batch: int, seconds: float, repeats: int) -> float:
    env = PixelWorldEnv(batch_size=batch, seed=0)
    td = env.reset()
    generator = torch.Generator().manual_seed(0)
    state = {"td": td}

    def step_once():
        td = state["td"]
        td["action"] = (torch.rand(batch, 2, generator=generator) - 0.5) * 0.1
        _, state["td"] = env.step_and_maybe_reset(td)

    return _timed(step_once, batch, seconds, repeats)


def gymnasium_rate(batch: int, seconds: float, repeats: int) -> float:
    vector = gym.vector.SyncVectorEnv([lambda: gym.make("rwdr/PixelWorld-v0")] * batch)
    vector.reset(seed=0)
    rng = np.random.default_rng(0)

    def step_once():
        vector.step(rng.uniform(-0.05, 0.05, (batch, 2)).astype(np.float32))

    rate = _timed(step_once, batch, seconds, repeats)
    vector.close()
    return rate


def main(argv=None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 25, 1000])
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # the machine is shared; one thread is also what a sweep job gets
    lines = [
        f"torch {torch.__version__}, 1 thread, median of {args.repeats} x {args.seconds:g} s",
        "",
        "| B | PixelWorldEnv (TorchRL) steps/s | SyncVectorEnv (Gymnasium) steps/s | ratio |",
        "|---:|---:|---:|---:|",
    ]
    for batch in args.batch:
        ours = torchrl_rate(batch, args.seconds, args.repeats)
        theirs = gymnasium_rate(batch, args.seconds, args.repeats)
        lines.append(f"| {batch} | {ours:,.0f} | {theirs:,.0f} | {ours / theirs:.1f}x |")
    table = "\n".join(lines)
    print(table)
    return table


if __name__ == "__main__":
    main()

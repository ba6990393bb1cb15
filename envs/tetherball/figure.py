"""Picture of a planner's hit: ``python -m rwdr.envs.tetherball.figure [PATH] [--seed S]``.

Draws a turn, plays the scripted planner's swing through its DMP imitation and saves three
frames (approach, hit, return) side by side to ``docs/figures/tetherball_hit.png`` by default.
Needs an OpenGL context (``MUJOCO_GL=egl`` without a display).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from rwdr.envs.tetherball.env import TetherballEnv
from rwdr.envs.tetherball.planner import InterceptPlanner, demo_weights


def hit_frames(seed: int = 3, width: int = 640, height: int = 480) -> tuple[list, dict]:
    """Frames 0.25 s before the hit, at the hit and 0.25 s after, and the step's info."""
    env = TetherballEnv(render_mode="rgb_array", width=width, height=height)
    planner = InterceptPlanner(env.params)
    for s in range(seed, seed + 100):
        _, info = env.reset(seed=s)
        weights = demo_weights(planner, planner.plan(info["state"]), info["state"])
        _, _, _, _, out = env.step(weights)
        if out["returned"]:
            break
    t = out["t_hit"]
    frames = env.render_turn(times=[max(t - 0.25, 0.0), t, t + 0.25])
    env.close()
    return frames, out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", nargs="?", default="docs/figures/tetherball_hit.png")
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args(argv)
    import matplotlib.image

    frames, out = hit_frames(args.seed)
    Path(args.path).parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(args.path, np.concatenate(frames, axis=1))
    print(f"saved {args.path}: hit at t = {out['t_hit']:.3f} s, returned = {out['returned']}")


if __name__ == "__main__":
    main()

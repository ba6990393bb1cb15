"""B copies of a Gymnasium env as one batched TorchRL env (``task=gym``).

Gymnasium's vector envs either reset a row on their own (and hand back the next episode's first
observation in place of the last one) or refuse a step on a row that has ended. rwdr needs a
third behaviour, so this env steps the copies itself:

* A row that has ended (terminated or truncated) is **absorbing** until it is reset: stepping it
  again does not call its env, repeats its last observation, gives reward 0 and ``done`` True.
  The Collector resets ended rows right away (``_reset`` mask); the noise-free evaluation never
  resets, so its ended rows stay put while the others finish (docs/method.md, "Gymnasium tasks").
* Actions are clipped to the action box before the env sees them. The policy's sample, which
  the refit's weighted maximum likelihood reads, stays as drawn: the clip is part of the
  environment's dynamics, so the Gaussian's likelihood of what it drew is the right one.
* Each row has its own random stream: row j of the block seeded s is reset first with a seed
  spawned from ``SeedSequence(s)``, then continues its env's ``np_random``. A list of K seeds
  gives K equal blocks, block k drawn as the env of seed k alone (trials in lockstep), and the
  rows' generator states are what a checkpoint keeps.

Observations become float32; the step count is kept here (the env's ``TimeLimit``, made with
``max_episode_steps``, truncates at the horizon). What a user's env returns is checked where it
is made (``rwdr.tasks``), so that a wrong shape or reward names the env.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from rwdr.envs.specs import done_spec, seed_blocks


def row_seeds(seed: int | Sequence[int] | None, batch: int) -> list[int | None]:
    """The first-reset seed of each of ``batch`` rows: row j of a block seeded s gets the j-th
    child of ``SeedSequence(s)`` (independent streams, none shared between nearby seeds)."""
    seeds: list[int | None] = []
    for block_seed, rows in seed_blocks(seed, batch):
        if block_seed is None:
            seeds.extend([None] * rows)
            continue
        children = np.random.SeedSequence(block_seed).spawn(rows)
        seeds.extend(int(child.generate_state(1)[0]) for child in children)
    return seeds


# what step_mdp leaves out of the next root, and the entries it takes from the step's "next"
_NOT_CARRIED = frozenset({"next", "action", "reward", "_reset", "done", "terminated", "truncated"})
_FROM_NEXT = ("observation", "step_count", "done", "terminated", "truncated")


class GymBatchEnv(EnvBase):
    """``batch`` Gymnasium envs from ``make_env`` stepped as one TorchRL env of batch [B].

    ``make_env()`` must return a fresh env with flat Box observation and action spaces. Keys:
    ``observation`` [B, m] float32, ``step_count`` [B, 1], ``action`` [B, a] (bounded by the
    action space), ``reward`` [B, 1], ``done``/``terminated``/``truncated`` [B, 1].

    >>> import gymnasium as gym
    >>> env = GymBatchEnv(lambda: gym.make("Pendulum-v1"), batch=3, seed=0)
    >>> td = env.rollout(5)
    >>> td.batch_size, td["next", "reward"].shape
    (torch.Size([3, 5]), torch.Size([3, 5, 1]))
    """

    def __init__(
        self,
        make_env: Callable[[], gym.Env],
        batch: int,
        seed: int | Sequence[int] | None = None,
        device="cpu",
    ):
        super().__init__(device=device, batch_size=torch.Size([batch]))
        self._envs = [make_env() for _ in range(batch)]
        observation_space = self._envs[0].observation_space
        action_space = self._envs[0].action_space
        self._observation_shape = tuple(observation_space.shape)
        self._low = np.asarray(action_space.low, dtype=np.float64)
        self._high = np.asarray(action_space.high, dtype=np.float64)
        bs = self.batch_size
        m, a = observation_space.shape[0], action_space.shape[0]
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*bs, m), device=self.device),
            step_count=Unbounded(shape=(*bs, 1), dtype=torch.int64, device=self.device),
            shape=bs,
            device=self.device,
        )
        self.action_spec = Bounded(
            torch.as_tensor(self._low, dtype=torch.float32).expand(*bs, a),
            torch.as_tensor(self._high, dtype=torch.float32).expand(*bs, a),
            shape=(*bs, a),
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(*bs, 1), device=self.device)
        self.done_spec = done_spec(bs, self.device)
        self._observation = np.zeros((batch, m), dtype=np.float32)
        # [B, 1], the entries' shapes: a step's tensors are plain copies of them
        self._steps = np.zeros((batch, 1), dtype=np.int64)
        self._terminated = np.zeros((batch, 1), dtype=bool)
        self._truncated = np.zeros((batch, 1), dtype=bool)
        self._pending_seeds: list[int | None] = [None] * batch
        self._on_cpu = self.device == torch.device("cpu")
        self._set_seed(seed)

    # ------------------------------------------------------------------ seeding and state
    def _set_seed(self, seed: int | Sequence[int] | None):
        """Each row's next reset is seeded (once); ``seed`` as in ``seed_blocks``."""
        self._pending_seeds = row_seeds(seed, self.batch_size[0])
        self._blocks = len(seed_blocks(seed, self.batch_size[0]))

    def _block_rows(self, block: int | None) -> range:
        if block is None:
            return range(self.batch_size[0])
        size = self.batch_size[0] // self._blocks
        return range(block * size, (block + 1) * size)

    def rng_state(self, block: int | None = None) -> list[str]:
        """Each row's generator state and pending first-reset seed, as JSON strings
        (checkpoints hold only plain values); ``block``: one seed block's rows."""
        return [
            json.dumps(
                {
                    "np_random": self._envs[i].unwrapped.np_random.bit_generator.state,
                    "pending_seed": self._pending_seeds[i],
                }
            )
            for i in self._block_rows(block)
        ]

    def set_rng_state(self, states: list[str], block: int | None = None) -> None:
        rows = self._block_rows(block)
        if len(states) != len(rows):
            raise ValueError(f"rng state has {len(states)} rows, this env {len(rows)}")
        for i, text in zip(rows, states, strict=True):
            state = json.loads(text)
            self._envs[i].unwrapped.np_random.bit_generator.state = state["np_random"]
            self._pending_seeds[i] = state["pending_seed"]

    # ------------------------------------------------------------------ reset and step
    def _entries(self) -> dict[str, torch.Tensor]:
        """The rows' state as new tensors (never views of the state arrays, which the next
        step overwrites), each with its spec's shape and dtype, on the env's device."""
        entries = {
            "observation": torch.from_numpy(self._observation.copy()),
            "step_count": torch.from_numpy(self._steps.copy()),
            "done": torch.from_numpy(self._terminated | self._truncated),
            "terminated": torch.from_numpy(self._terminated.copy()),
            "truncated": torch.from_numpy(self._truncated.copy()),
        }
        if self._on_cpu:
            return entries
        return {key: value.to(self.device) for key, value in entries.items()}

    def _output(self, reward: np.ndarray | None = None) -> TensorDict:
        entries = self._entries()
        if reward is not None:
            reward = torch.from_numpy(reward)
            entries["reward"] = reward if self._on_cpu else reward.to(self.device)
        # Unchecked: every entry has its spec's shape and dtype. On the env's device, which
        # the Collector's carrier then has: a carrier without one is cast entry by entry to
        # the storing device at every step.
        return TensorDict._new_unsafe(entries, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDict:
        if tensordict is not None and "_reset" in tensordict.keys():
            rows = tensordict.get("_reset").reshape(-1).cpu().numpy().nonzero()[0]
        else:
            rows = range(self.batch_size[0])
        self._reset_rows(rows)
        return self._output()

    def _step_and_maybe_reset(
        self, tensordict: TensorDictBase
    ) -> tuple[TensorDictBase, TensorDictBase]:
        """``EnvBase``'s step, ``step_mdp`` and reset of ended rows, without their generic
        machinery (a Collector step's largest cost after the env's own, docs/benchmarks.md
        item 9): ``_step`` already returns every key with its spec's shape and dtype, and the
        next root is built here as ``step_mdp`` builds it, the root's other entries (the
        policy's) kept and the step's ``next`` entries, reward aside, on top. Rows that ended
        are reset first, and the next root then holds new tensors, so that the stored ``next``
        entries stay as they were. A tensordict that asks for more (a partial ``_step`` mask,
        preset ``next`` entries, nested or non-tensor entries) takes EnvBase's way."""
        keys = tensordict.keys()
        if "_step" in keys or "next" in keys or type(tensordict) is not TensorDict:
            return super()._step_and_maybe_reset(tensordict)
        root = {}
        for key, value in tensordict.items():
            if key not in _NOT_CARRIED:
                if not isinstance(value, torch.Tensor):
                    return super()._step_and_maybe_reset(tensordict)
                root[key] = value
        step = self._output(self._step_rows(tensordict.get("action")))
        tensordict._set_str("next", step, validated=True, inplace=False, non_blocking=False)
        ended = self._terminated | self._truncated
        if ended.any():
            self._reset_rows(np.flatnonzero(ended))
            root.update(self._entries())
        else:
            root.update((key, step.get(key)) for key in _FROM_NEXT)
        return tensordict, TensorDict._new_unsafe(
            root, batch_size=self.batch_size, device=self.device
        )

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``EnvBase.maybe_reset``'s result without its generic machinery (about 1 ms per
        partial reset, paid at most steps of an env whose episodes are short): the ended rows
        are reset here and the next root's entries are replaced by new tensors, so the batch's
        stored ``next`` entries, which share storage with them, stay as they were."""
        done = tensordict.get("done", None)
        if done is None or not done.any():
            return tensordict
        self._reset_rows(done.reshape(-1).cpu().numpy().nonzero()[0])
        return tensordict.update(self._output())

    def _reset_rows(self, rows) -> None:
        for i in rows:
            observation, _ = self._envs[i].reset(seed=self._pending_seeds[i])
            self._pending_seeds[i] = None
            self._observation[i] = observation
            self._steps[i] = 0
            self._terminated[i] = self._truncated[i] = False

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        return self._output(self._step_rows(tensordict.get("action")))

    def _step_rows(self, action: torch.Tensor) -> np.ndarray:
        """Steps every row that has not ended with its clipped action; the rewards [B, 1]."""
        action = action.detach().cpu().numpy().astype(np.float64)
        # np.clip's values, without its dispatch; NaN stays NaN: the env decides
        np.minimum(np.maximum(action, self._low, out=action), self._high, out=action)
        reward = np.zeros((self.batch_size[0], 1), dtype=np.float32)
        alive = np.flatnonzero(~(self._terminated | self._truncated))
        envs, observations = self._envs, self._observation
        terminated, truncated = self._terminated, self._truncated
        for i in alive.tolist():
            observations[i], reward[i], end, cut, _ = envs[i].step(action[i])
            terminated[i], truncated[i] = bool(end), bool(cut)
        self._steps[alive] += 1
        return reward

    def close(self, *, raise_if_closed: bool = True):
        for env in self._envs:
            env.close()
        super().close(raise_if_closed=raise_if_closed)

"""Tetherball as a batched TorchRL env: B turns at once, one step per turn.

``reset`` draws B incoming balls and returns their 20-variable contexts; ``step`` takes B x 24
DMP weights, simulates the B turns on ``mujoco.rollout``'s threads and ends every row
(``terminated``). The rules and the reward are
:class:`rwdr.envs.tetherball.sim.TetherballSimulator`'s (the Gymnasium env's docstring states
them); this view only batches them for a Collector.
Numerically unstable turns keep the simulator's reward (NaN by default) and set ``unstable``;
the trainer leaves them out of the fit and counts them.
"""

from __future__ import annotations

import json

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from rwdr.envs.specs import done_spec, flag_spec, seed_blocks
from rwdr.envs.tetherball.model import TetherballParams
from rwdr.envs.tetherball.opponent import OpponentState
from rwdr.envs.tetherball.sim import TetherballSimulator
from rwdr.envs.tetherball.vision import BallView

FLAGS = ("returned", "hit", "unstable", "pole_hit")


class TetherballBatchEnv(EnvBase):
    """B tetherball turns (contextual episodic: observation = context, action = DMP weights).

    Args:
        batch: turns per step (B).
        params: the game (default :class:`TetherballParams`).
        seed: seed of the turns' random stream.
        nthread: threads of ``mujoco.rollout``.
        features: the controller's context basis (``rwdr.envs.context_features.ContextBasis``:
            contexts [B, 20 + K] -> features [B, dim]); None: the context variables.
        distractors: K opponent-state variables appended to the 20-variable context
            (:class:`rwdr.envs.tetherball.opponent.OpponentState`, seeded from ``seed`` on a
            stream of their own: the turns are those of ``distractors=0``); 0: none.
        image: N > 0 appends an N x N grey render of the turn's start from the robot
            (:class:`rwdr.envs.tetherball.vision.BallView`, after the distractors; needs an
            OpenGL context, else ``NoRenderer``); 0: none.
    """

    def __init__(
        self,
        batch: int,
        params: TetherballParams | None = None,
        seed: int | None = None,
        nthread: int = 1,
        device="cpu",
        features=None,
        distractors: int = 0,
        image: int = 0,
    ):
        super().__init__(batch_size=torch.Size([batch]), device=device)
        self.simulator = TetherballSimulator(params)
        self.nthread = nthread
        self.features = features
        self.distractors = int(distractors)
        if self.distractors < 0:
            raise ValueError(f"distractors must be >= 0, got {distractors}")
        bs, sim = self.batch_size, self.simulator
        bounds = sim.context_bounds()
        self._opponent = None
        if self.distractors:
            self._opponent = OpponentState(batch, self.distractors, seed)
            self._opponent.turns -= 1  # each reset starts the row's next turn: the first is 0
            extra = self._opponent.bounds()
            bounds = tuple(np.r_[b, o] for b, o in zip(bounds, extra, strict=True))
        self._view = None
        if image:
            self._view = BallView(self.simulator.model, image)
            pixels = self._view.dim
            bounds = (np.r_[bounds[0], np.zeros(pixels)], np.r_[bounds[1], np.ones(pixels)])
            self._images = np.zeros((batch, pixels))
        low, high = (torch.as_tensor(b, dtype=torch.float32) for b in bounds)
        limit = sim.params.max_weight
        if features is None:
            observation = Bounded(low.expand(*bs, -1), high.expand(*bs, -1), device=self.device)
        else:  # products and kernels of the context: no box worth stating
            observation = Unbounded(shape=(*bs, features.dim), device=self.device)
        self.observation_spec = Composite(
            observation=observation,
            **{flag: flag_spec(bs, self.device) for flag in FLAGS},
            shape=bs,
            device=self.device,
        )
        self.action_spec = Bounded(-limit, limit, shape=(*bs, sim.action_dim), device=self.device)
        self.reward_spec = Unbounded(shape=(*bs, 1), device=self.device)
        self.done_spec = done_spec(bs, self.device)
        self._set_seed(seed)
        self._contexts = np.zeros((batch, sim.context_dim))
        self._states = np.zeros((batch, sim.nstate))

    def _set_seed(self, seed):
        """One generator; a sequence of K seeds gives K blocks of turns, block k drawn as a
        ``TetherballBatchEnv(B // K, seed=seed[k])`` (``rwdr.envs.specs.seed_blocks``)."""
        self._rngs = [np.random.default_rng(s) for s, _ in seed_blocks(seed, self.batch_size[0])]

    def rng_state(self, block: int | None = None) -> list[str]:
        """The turns' generator states (as JSON: checkpoints hold only plain values);
        ``block``: one seed block's."""
        rngs = self._rngs if block is None else [self._rngs[block]]
        states = [json.dumps(rng.bit_generator.state) for rng in rngs]
        if self._opponent is not None:  # the distractors' turn counts (rwdr...opponent)
            states.append(self._opponent.state(block, len(self._rngs)))
        return states

    def set_rng_state(self, states: list[str], block: int | None = None) -> None:
        rngs = self._rngs if block is None else [self._rngs[block]]
        states = list(states)
        if self._opponent is not None and len(states) == len(rngs) + 1:
            self._opponent.set_state(states.pop(), block, len(self._rngs))
        if len(states) != len(rngs):
            raise ValueError(f"rng state has {len(states)} generators, this env {len(rngs)}")
        for rng, state in zip(rngs, states, strict=True):
            rng.bit_generator.state = json.loads(state)

    def _flags(self, info: dict | None = None) -> dict[str, torch.Tensor]:
        b = self.batch_size[0]
        out = {}
        for flag in FLAGS:
            value = np.zeros(b, dtype=bool) if info is None else np.asarray(info[flag], bool)
            out[flag] = torch.as_tensor(value, device=self.device).reshape(b, 1)
        return out

    @property
    def contexts(self) -> np.ndarray:
        """The turns' contexts [B, 20 + K + N^2]: the simulator's 20 variables, the
        distractors, the image."""
        parts = [self._contexts]
        if self._opponent is not None:
            parts.append(self._opponent.values())
        if self._view is not None:
            parts.append(self._images)
        return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)

    def _observation(self) -> torch.Tensor:
        contexts = self.contexts if self.features is None else self.features(self.contexts)
        return torch.as_tensor(contexts, dtype=torch.float32, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        b = self.batch_size[0]
        rows = np.arange(b)
        if tensordict is not None and "_reset" in tensordict.keys():
            rows = np.flatnonzero(tensordict.get("_reset").reshape(b).cpu().numpy())
        block = b // len(self._rngs)
        for k, rng in enumerate(self._rngs):  # each block's turns from its own stream
            mine = rows[(rows >= k * block) & (rows < (k + 1) * block)]
            if mine.size:
                contexts, states, _ = self.simulator.reset_batch(rng, mine.size)
                self._contexts[mine], self._states[mine] = contexts, states
        if self._opponent is not None:
            self._opponent.advance(rows)
        if self._view is not None and rows.size:
            self._images[rows] = self._view(self._states[rows])
        zeros = torch.zeros(b, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            observation=self._observation(),
            done=zeros,
            terminated=zeros.clone(),
            truncated=zeros.clone(),
            **self._flags(),
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get("action").detach().cpu().numpy().astype(np.float64)
        rewards, info = self.simulator.simulate(self._states, actions, nthread=self.nthread)
        b = self.batch_size[0]
        ones = torch.ones(b, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            observation=self._observation(),
            reward=torch.as_tensor(rewards, dtype=torch.float32, device=self.device).reshape(b, 1),
            done=ones,
            terminated=ones.clone(),
            truncated=torch.zeros_like(ones),
            **self._flags(info),
            batch_size=self.batch_size,
            device=self.device,
        )

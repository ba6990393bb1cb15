"""Config -> batched TorchRL env: the one place tasks are made (pixelworld, lqr, Gymnasium)."""

from __future__ import annotations

import importlib
import inspect
import math
import signal
import sys
from collections.abc import Callable
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.envs import EnvBase

import rwdr.envs  # noqa: F401  (registers rwdr/PixelWorld-v0)
from rwdr.config import TASKS, ConfigError
from rwdr.envs.distractors import DistractedEnv, DistractedPolicy, DistractorParams
from rwdr.envs.gym_batch import GymBatchEnv
from rwdr.envs.lqr import LQRParams, RedundantLQREnv
from rwdr.envs.pixelworld import PixelWorldEnv, PixelWorldParams, image_to_rgb
from rwdr.errors import UserPartError
from rwdr.evaluate import episode_observations

# What the user's env code may raise: everything but the signals rwdr.train turns into its own
# exception (a BaseException that is neither of these); sys.exit and a KeyboardInterrupt raised
# by the env are its failures, not a request to stop rwdr quietly.
USER_EXITS = (Exception, SystemExit, KeyboardInterrupt)
FLOAT32_MAX = float(np.finfo(np.float32).max)


@dataclass
class Task:
    """What the trainer needs to know about a task."""

    name: str
    # (batch size, seed) -> env with batch_size [B]; a list of K seeds: K equal row blocks, block k
    # seeded as the env of seed k alone (trials in lockstep)
    make_env: Callable[[int, int | list[int]], EnvBase]
    n_features: int
    n_actions: int
    episodes: int
    horizon: int
    success_keys: dict[str, str] = field(default_factory=dict)  # metric -> per-step bool key
    image_shape: tuple[int, int] | None = None  # features drawn as images in TensorBoard
    # (policy, seed, frames) -> RGB frames [N, H, W, 3] uint8 of one noise-free evaluation
    # episode, for TensorBoard
    render_episode: Callable[..., np.ndarray] | None = None
    # contextual episodic tasks (one step per episode; the refit keeps the last keep_episodes)
    keep_episodes: int | None = None
    # rows flagged by this key (e.g. numerically unstable turns) are left out of fits and returns
    exclude_key: str | None = None
    # (n, seed) -> [n, m] observations of the initial controller, where a task can draw them
    # without simulating (contexts); otherwise they are collected
    initial_observations: Callable[[int, int], torch.Tensor] | None = None
    # seed -> (observations [N, m], actions [N, a]): demonstrations for an imitation start
    demonstrations: Callable[[int], tuple[torch.Tensor, torch.Tensor]] | None = None
    # the observation columns the imitation start regresses on (None: all): a richer context
    # basis than its demonstrations can determine starts from its linear block
    start_columns: slice | None = None
    # step-based tasks: which of a batch's episodes the refit keeps ("complete" or "first";
    # docs/method.md, "Gymnasium tasks")
    refit_episodes: str = "complete"


def make_task(cfg: DictConfig, device: torch.device) -> Task:
    """The task ``cfg.name`` of the registry ``rwdr.config.TASKS``, with its distractors."""
    maker = TASKS[cfg.name].make
    if cfg.get("kwargs") and cfg.name != "gym":
        raise ConfigError(
            f"task.kwargs is passed to gymnasium.make, for task=gym only; task={cfg.name} would "
            "ignore it: drop the task.kwargs overrides"
        )
    task = maker(cfg, device)
    task.refit_episodes = cfg.get("refit_episodes", task.refit_episodes)
    return with_distractors(task, cfg)


def _makes(name: str):
    """Register the decorated function as the maker of task ``name`` in ``rwdr.config.TASKS``."""

    def register(maker: Callable) -> Callable:
        TASKS[name].make = maker
        return maker

    return register


def with_distractors(task: Task, cfg: DictConfig) -> Task:
    """``task`` whose envs append ``cfg.distractors.dims`` irrelevant features to the
    observation (rwdr.envs.distractors); unchanged where that is 0."""
    if "distractors" not in cfg or cfg.distractors.dims == 0:
        return task
    params = DistractorParams.from_mapping(OmegaConf.to_container(cfg.distractors))
    make_env, render = task.make_env, task.render_episode
    task.make_env = lambda batch, seed: DistractedEnv(make_env(batch, seed), params, seed)
    task.n_features += params.dims
    if render is not None:  # the plain env's frames, the controller fed what it learned on
        task.render_episode = lambda policy, seed, frames: render(
            DistractedPolicy(policy, params, seed), seed, frames
        )
    return task


@_makes("pixelworld")
def _pixelworld(cfg: DictConfig, device) -> Task:
    params = PixelWorldParams.from_mapping(OmegaConf.to_container(cfg))
    return Task(
        name="pixelworld",
        make_env=lambda batch, seed: PixelWorldEnv(batch, params, device=device, seed=seed),
        n_features=params.n_features,
        n_actions=2,
        episodes=cfg.episodes,
        horizon=params.horizon,
        success_keys={"coin_rate": "coin_collected", "delivery_rate": "delivered"},
        image_shape=(params.grid_size, params.grid_size),
        render_episode=lambda policy, seed, frames: _pixelworld_episode(
            params, device, policy, seed, frames
        ),
    )


def _pixelworld_episode(params, device, policy, seed: int, frames: int) -> np.ndarray:
    """``frames`` evenly spaced images of one noise-free episode, in the env's colours."""
    env = PixelWorldEnv(1, params, device=device, seed=seed)
    observations = episode_observations(env, policy, params.horizon).cpu().numpy()
    picked = np.unique(np.linspace(0, len(observations) - 1, frames).round().astype(int))
    shape = (params.grid_size, params.grid_size)
    return np.stack([image_to_rgb(observations[i].reshape(shape), params, scale=4) for i in picked])


@_makes("lqr")
def _lqr(cfg: DictConfig, device) -> Task:
    params = LQRParams.from_mapping(OmegaConf.to_container(cfg))
    return Task(
        name="lqr",
        make_env=lambda batch, seed: RedundantLQREnv(batch, params, device=device, seed=seed),
        n_features=params.n_features,
        n_actions=params.action_dim,
        episodes=cfg.episodes,
        horizon=params.horizon,
    )


def _make_gymnasium(env_id: str, horizon: int, kwargs: dict) -> gym.Env:
    """``gym.make``, with the user's module imported first, and every call into the env (its
    reset, step and close) guarded by :class:`_UserEnv`: what they raise names ``task.id``."""
    part = f"task.id {env_id!r}"
    module = env_id.split(":")[0] if ":" in env_id else None
    if module:  # Gymnasium imports it too; importing here first tells its errors apart
        try:
            importlib.import_module(module)
        except USER_EXITS as error:
            raise UserPartError(part, f"importing {module}", error) from error
    check_env_kwargs(env_id, kwargs)
    try:
        env = gym.make(env_id, max_episode_steps=horizon, **kwargs)
    except gym.error.Error as error:  # an unknown id or version: the config names no env
        text = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise ConfigError(f"task.id {env_id!r} cannot be made by Gymnasium: {text}") from None
    except USER_EXITS as error:
        doing = f"making the env with task.kwargs={kwargs}" if kwargs else "making the env"
        raise UserPartError(part, doing, error) from error
    return _UserEnv(env, part)


def check_env_kwargs(env_id: str, kwargs: dict) -> None:
    """Refuse a ``task.kwargs`` key that the env's constructor does not take, where its
    signature says (a constructor with ``**kwargs`` takes any); an id or entry point that
    cannot be looked up is left to ``gym.make``, which names it."""
    try:
        spec = gym.spec(env_id.split(":", 1)[-1])
        entry = spec.entry_point
        creator = entry if callable(entry) else gym.envs.registration.load_env_creator(entry)
        parameters = inspect.signature(creator).parameters.values()
    except Exception:
        return
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
        return
    taken = {p.name for p in parameters if p.kind is not inspect.Parameter.VAR_POSITIONAL}
    taken |= {"render_mode"}  # gym.make passes it on, and an env without it refuses it itself
    unknown = [key for key in kwargs if key not in taken]
    if unknown:
        raise ConfigError(
            f"task.kwargs.{unknown[0]}: the constructor of task.id {env_id!r} takes no argument "
            f"{unknown[0]!r}; it takes {', '.join(sorted(taken - {'self'})) or 'none'}"
        )


# rewards that need no conversion check (bool is not among them: type(True) is bool)
_PLAIN_NUMBERS = (float, int, np.float64, np.float32)


class _UserEnv(gym.Wrapper):
    """A Gymnasium env whose reset, step and close raise :class:`UserPartError` naming the
    env's ``task.id`` instead of whatever the env's own code raised (same values, same
    random draws: it only relays)."""

    def __init__(self, env: gym.Env, part: str):
        super().__init__(env)
        self._part = part
        # read once: a Wrapper's observation_space walks down the wrapper chain at each read
        self._shape = tuple(env.observation_space.shape)

    def _relay(self, doing: str, call, *args, **kwargs):
        try:
            return call(*args, **kwargs)
        except BaseException as error:
            self._raise_relayed(error, doing)

    def _raise_relayed(self, error: BaseException, doing: str):
        """Called inside an ``except`` block: re-raises ``error`` as the :class:`UserPartError`
        it stands for, or as itself."""
        if isinstance(error, UserPartError):
            raise error
        if isinstance(error, KeyboardInterrupt):
            if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
                raise error  # Python's own handler: it may be the user's Ctrl-C (rwdr.api.fit)
            raise UserPartError(self._part, doing, error) from error
        if isinstance(error, USER_EXITS):
            raise UserPartError(self._part, doing, error) from error
        raise error

    def reset(self, **kwargs):
        observation, info = self._relay("its reset", self.env.reset, **kwargs)
        if not self._plain_observation(observation):
            self._check_observation(observation, "reset")
        return observation, info

    def step(self, action):
        # the relay inlined (no call through it at every row's every step), and the common case
        # checked at a fraction of the general checks' cost: an array of the space's shape and
        # a number that float32 holds (InvertedPendulum's reward is an int)
        try:
            observation, reward, terminated, truncated, info = self.env.step(action)
        except BaseException as error:
            self._raise_relayed(error, "its step")
        if not self._plain_observation(observation):
            self._check_observation(observation, "step")
        if type(reward) in _PLAIN_NUMBERS and -FLOAT32_MAX <= reward <= FLOAT32_MAX:
            return observation, float(reward), terminated, truncated, info
        return observation, self._checked_reward(reward), terminated, truncated, info

    def _plain_observation(self, observation) -> bool:
        """Whether ``observation`` is a numeric array of the space's shape (what the general
        check :meth:`_check_observation` passes), told without its conversions."""
        return (
            type(observation) is np.ndarray
            and observation.shape == self._shape
            and observation.dtype.kind in "biuf"
        )

    def _checked_reward(self, reward) -> float:
        """The reward as the float the batch holds (float32): a number, and one that float32
        holds (NaN and infinity pass: the batch check names the iteration)."""
        if isinstance(reward, np.ndarray) and reward.size == 1:
            reward = reward.reshape(())[()]
        if not isinstance(reward, int | float | np.number | np.bool_):
            problem = f"its reward must be a number, got {type(reward).__name__} {reward!r:.40}"
            raise UserPartError(self._part, "its step", TypeError(problem))
        value = float(reward)
        if math.isfinite(value) and abs(value) > FLOAT32_MAX:
            problem = (
                f"its reward {value:.3g} does not fit the float32 the batch holds "
                f"(|reward| <= {FLOAT32_MAX:.3g})"
            )
            raise UserPartError(self._part, "its step", OverflowError(problem))
        return value

    def _check_observation(self, observation, doing: str) -> None:
        shape = np.shape(observation)
        if shape != self._shape:
            problem = (
                f"it returned an observation of shape {shape}; its observation_space has "
                f"shape {self._shape}"
            )
            raise UserPartError(self._part, f"its {doing}", ValueError(problem))
        kind = np.asarray(observation).dtype
        if kind.kind not in "biuf":  # what the float32 batch can hold
            problem = f"it returned an observation of dtype {kind}, not numbers"
            raise UserPartError(self._part, f"its {doing}", TypeError(problem))

    def close(self):
        return self._relay("its close", self.env.close)


def gym_horizon(env_id: str, horizon: int | None, kwargs: dict) -> int:
    """``task.horizon``, or the env's ``max_episode_steps`` when it is None; a horizon shorter
    than the env's own limit is said on stderr (it truncates every episode)."""
    limit = _make_gymnasium(env_id, None, kwargs).spec.max_episode_steps
    if horizon is None:
        if limit is None:
            raise ConfigError(
                f"task.horizon=None is not allowed for task.id={env_id!r}: the env has no "
                "max_episode_steps, so set task.horizon"
            )
        return int(limit)
    if limit is not None and horizon < limit:
        print(
            f"rwdr: task.horizon={horizon} truncates {env_id}'s episodes (its max_episode_steps "
            f"is {limit})",
            file=sys.stderr,
        )
    return int(horizon)


@_makes("gym")
def _gymnasium(cfg: DictConfig, device) -> Task:
    kwargs = OmegaConf.to_container(cfg.kwargs)
    horizon = gym_horizon(cfg.id, cfg.horizon, kwargs)
    probe = _make_gymnasium(cfg.id, horizon, kwargs)
    for name, space in (("observation", probe.observation_space), ("action", probe.action_space)):
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ConfigError(
                f"task.id={cfg.id!r} has a {type(space).__name__}{getattr(space, 'shape', '')} "
                f"{name} space; rwdr needs flat Box observations and actions"
            )
    n_features, n_actions = probe.observation_space.shape[0], probe.action_space.shape[0]
    probe.close()

    def make_env(batch: int, seed: int | list[int]) -> EnvBase:
        return GymBatchEnv(
            lambda: _make_gymnasium(cfg.id, horizon, kwargs), batch, seed=seed, device=device
        )

    return Task(
        name=f"gym:{cfg.id}",
        make_env=make_env,
        n_features=n_features,
        n_actions=n_actions,
        episodes=cfg.episodes,
        horizon=horizon,
    )


@_makes("tetherball")
def _tetherball(cfg: DictConfig, device) -> Task:
    from rwdr.envs.context_features import ContextBasis
    from rwdr.envs.tetherball.batched import TetherballBatchEnv  # imports MuJoCo
    from rwdr.envs.tetherball.model import TetherballParams
    from rwdr.envs.tetherball.opponent import OpponentState
    from rwdr.envs.tetherball.planner import InterceptPlanner, demonstrations
    from rwdr.envs.tetherball.sim import TetherballSimulator
    from rwdr.envs.tetherball.vision import BallView, NoRenderer

    try:
        params = TetherballParams.from_kwargs(**OmegaConf.to_container(cfg.params))
    except (TypeError, ValueError) as error:
        raise ConfigError(f"task.params: {error}") from None
    simulator = TetherballSimulator(params)
    # the controller's context basis (rwdr.envs.context_features); linear: the context itself
    kind = cfg.get("context_features", "linear")
    # K opponent-state distractors appended to the context (rwdr.envs.tetherball.opponent)
    k = int(cfg.get("context_distractors", 0))
    # an N x N render of the turn's start from the robot (rwdr.envs.tetherball.vision)
    pixels = int(cfg.get("context_image", 0))
    view = None
    if pixels:
        if kind != "linear":
            raise ConfigError(
                f"task.context_image={pixels} takes task.context_features=linear only (the "
                f"{kind} basis of {pixels * pixels} pixels would be far too wide)"
            )
        try:
            view = BallView(simulator.model, pixels)
        except NoRenderer as error:
            raise ConfigError(str(error)) from None
    basis = None if kind == "linear" else ContextBasis.for_simulator(kind, simulator, k)
    features = (lambda s: s) if basis is None else basis  # noqa: E731

    def with_extras(contexts: np.ndarray, states: np.ndarray, seed: int) -> np.ndarray:
        """``contexts`` of fresh turns (their first) with their distractors, drawn from
        ``seed``'s opponent stream (not the ball's), and their images."""
        parts = [contexts]
        if k:
            parts.append(OpponentState(contexts.shape[0], k, seed).values())
        if view is not None:
            parts.append(view(states))
        return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)

    def make_env(batch: int, seed: int) -> EnvBase:
        return TetherballBatchEnv(
            batch,
            params,
            seed=seed,
            nthread=cfg.nthread,
            device=device,
            features=basis,
            distractors=k,
            image=pixels,
        )

    def initial_observations(n: int, seed: int) -> torch.Tensor:
        simulator = TetherballSimulator(params)
        contexts, states, _ = simulator.reset_batch(np.random.default_rng(seed), n)
        contexts = with_extras(contexts, states, seed)
        return torch.as_tensor(features(contexts), dtype=torch.float32, device=device)

    def imitation_demonstrations(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
        demos = demonstrations(
            InterceptPlanner(params), np.random.default_rng(seed), cfg.demonstrations
        )
        as_tensor = lambda x: torch.as_tensor(x, dtype=torch.float32, device=device)  # noqa: E731
        contexts = with_extras(demos["contexts"], demos["states"], seed)
        return as_tensor(features(contexts)), as_tensor(demos["weights"])

    plain = basis is None and not k and not pixels
    return Task(
        name="tetherball",
        make_env=make_env,
        n_features=simulator.context_dim + k + pixels**2 if basis is None else basis.dim,
        n_actions=simulator.action_dim,
        episodes=cfg.episodes,
        horizon=1,
        success_keys={"return_rate": "returned", "hit_rate": "hit", "unstable_rate": "unstable"},
        keep_episodes=cfg.keep_episodes,
        exclude_key="unstable",
        initial_observations=initial_observations,
        demonstrations=imitation_demonstrations,
        # a richer basis, distractors or an image: the start reads the 20 real variables only
        start_columns=None if plain else slice(0, simulator.context_dim),
        render_episode=lambda policy, seed, frames: _tetherball_turn(
            cfg, device, policy, seed, frames, lambda s, x: features(with_extras(s, x, seed))
        ),
    )


def _tetherball_turn(
    cfg: DictConfig, device, policy, seed: int, frames: int, features=lambda s, states: s
) -> np.ndarray:
    """``frames`` evenly spaced pictures of one turn of the noise-free controller, through
    MuJoCo's renderer (needs an OpenGL context: MUJOCO_GL=egl on a headless machine)."""
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from rwdr.envs.tetherball.env import TetherballEnv

    env = TetherballEnv(
        render_mode="rgb_array", width=320, height=240, **OmegaConf.to_container(cfg.params)
    )
    try:
        context, info = env.reset(seed=seed)
        contexts = features(context[None].astype(np.float64), info["state"][None])
        observation = torch.as_tensor(contexts, dtype=torch.float32, device=device)
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            td = policy(TensorDict(observation=observation, batch_size=[1]))
        weights = td.get("action")[0].double().cpu().numpy()
        env.step(weights / env.params.max_weight)  # the Gymnasium env's normalised actions
        times = np.linspace(0.0, env.turn_seconds, frames)
        return np.stack(env.render_turn(times=times))
    finally:
        env.close()

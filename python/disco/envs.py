"""The playtable as gymnasium environments: ``disco/Playtable-v0`` and its vector form.

Conventions follow LeRobot's simulation packages (gym-pusht, gym-aloha): an ``obs_type``
argument, observation keys ``agent_pos``, ``environment_state`` and ``pixels`` (a dict per
camera), ``render_mode="rgb_array"``, ``info["is_success"]``. The episode is judged by the
same rules as ``disco eval``: strict task success ends it (``terminated``, reward 1), so does
the early-stop rule without success (DynaGuide's first-motion protocol by default, as
``disco eval``; ``early_stop="none"`` runs full episodes), and the horizon truncates it.

Seeding reproduces ``disco eval``'s resets exactly: ``reset(seed=s)`` starts episode 0 of the
cell seeded ``s`` and each later ``reset()`` the next episode, so the first ``n`` episodes
after ``reset(seed=s)`` are the ``n`` rollouts of ``disco eval --seeds s --episodes n``.
``options={"episode": e}`` jumps to episode ``e``; ``options={"task": name}`` changes task.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _disco
from ._obs import ENV_STATE_DIM, FRAME_DIM, STATE_DIM, split

OBS_TYPES = ("state", "environment_state_agent_pos", "pixels", "pixels_agent_pos")
CAMERAS = tuple(_disco.Playtables.cameras())
ACTION_DIM = _disco.Playtables.action_dim()
FPS = _disco.Playtables.fps()


def _observation_space(obs_type: str, size: int) -> spaces.Space:
    def vector(dim: int) -> spaces.Box:
        return spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)

    pixels = spaces.Dict(
        {c: spaces.Box(0, 255, shape=(size, size, 3), dtype=np.uint8) for c in CAMERAS}
    )
    return {
        "state": vector(FRAME_DIM),
        "environment_state_agent_pos": spaces.Dict(
            {"agent_pos": vector(STATE_DIM), "environment_state": vector(ENV_STATE_DIM)}
        ),
        "pixels": spaces.Dict({"pixels": pixels}),
        "pixels_agent_pos": spaces.Dict({"pixels": pixels, "agent_pos": vector(STATE_DIM)}),
    }[obs_type]


class _Batch:
    """What both environments share: N playtables in Rust, their cell seed and episode
    counter, and the observation in the chosen format."""

    def __init__(self, num_envs, task, obs_type, early_stop, horizon, observation_size):
        if obs_type not in OBS_TYPES:
            raise ValueError(f"unknown obs_type {obs_type!r}; give one of {', '.join(OBS_TYPES)}")
        self.core = _disco.Playtables(num_envs, task, early_stop, horizon)
        self.obs_type = obs_type
        self.observation_size = observation_size
        self.seed = 0
        self.seeded = False
        self.next_episode = 0

    def observe(self) -> Any:
        frames = self.core.observations()
        if self.obs_type == "state":
            return frames
        obs = {}
        if self.obs_type.startswith("pixels"):
            obs["pixels"] = {c: self.core.render(c, self.observation_size) for c in CAMERAS}
        parts = split(frames)
        if self.obs_type == "environment_state_agent_pos":
            obs.update(parts)
        elif self.obs_type == "pixels_agent_pos":
            obs["agent_pos"] = parts["agent_pos"]
        return obs

    def reseed(self, seed: int | None, rng: np.random.Generator, options: dict | None) -> None:
        options = dict(options or {})
        task = options.pop("task", None)
        episode = options.pop("episode", None)
        options.pop("reset_mask", None)
        if options:
            raise ValueError(
                f"unknown reset options {sorted(options)}; the playtable takes task, episode"
            )
        if task is not None:
            self.core.set_task(task)
        if seed is not None:
            self.seed, self.next_episode = int(seed), 0
        elif not self.seeded:
            # gymnasium's rule: the first reset without a seed draws one.
            self.seed = int(rng.integers(2**63))
        self.seeded = True
        if episode is not None:
            if int(episode) < 0:
                raise ValueError(f"episode {episode}: give an episode index >= 0")
            self.next_episode = int(episode)

    def info(self, index: int) -> dict[str, Any]:
        episode, steps, success_step, first_event, stop = self.core.status(index)
        return {
            "is_success": success_step is not None,
            "task": self.core.task,
            "seed": self.seed,
            "episode": episode,
            "steps": steps,
            "first_event": first_event[0] if first_event else None,
            "stop": stop,
        }


def _check_rendering(render_mode: str | None, render_camera: str) -> None:
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode {render_mode!r}: the playtable renders 'rgb_array'")
    if render_camera not in CAMERAS:
        raise ValueError(f"unknown camera {render_camera!r}; give one of {', '.join(CAMERAS)}")


def _at(obs: Any, i: int) -> Any:
    if isinstance(obs, dict):
        return {k: _at(v, i) for k, v in obs.items()}
    return obs[i]


class PlaytableEnv(gym.Env):
    """One playtable episode at a time (``gymnasium.make("disco/Playtable-v0", ...)``).

    Args:
        task: the task judged (``disco.tasks()`` lists them).
        obs_type: ``state`` (the 32-value frame: ``agent_pos`` then ``environment_state``),
            ``environment_state_agent_pos``, ``pixels`` or ``pixels_agent_pos``.
        render_mode: ``"rgb_array"`` (or None).
        early_stop: ``first-motion`` (``disco eval``'s default) or ``none`` (full episodes).
        horizon: steps before truncation (``disco eval``'s 400).
        observation_size: side of the ``pixels`` images.
        render_size: side of the image ``render()`` returns.
        render_camera: the camera ``render()`` shows (``static`` or ``gripper``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(
        self,
        task: str = "drawer_open",
        obs_type: str = "state",
        render_mode: str | None = "rgb_array",
        early_stop: str = "first-motion",
        horizon: int = 400,
        observation_size: int = 84,
        render_size: int = 256,
        render_camera: str = "static",
    ):
        _check_rendering(render_mode, render_camera)
        self._batch = _Batch(1, task, obs_type, early_stop, horizon, observation_size)
        self.render_mode = render_mode
        self.render_size = render_size
        self.render_camera = render_camera
        self.observation_space = _observation_space(obs_type, observation_size)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        self._ended = True

    @property
    def task(self) -> str:
        return self._batch.core.task

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        b = self._batch
        b.reseed(seed, self.np_random, options)
        b.core.reset(0, b.seed, b.next_episode)
        b.next_episode += 1
        self._ended = False
        return _at(b.observe(), 0), self._batch.info(0)

    def step(self, action):
        if self._ended:
            raise RuntimeError("the episode has ended (or never began): call reset() first")
        action = np.asarray(action, dtype=np.float32).reshape(1, -1)
        if action.shape[1] != ACTION_DIM:
            raise ValueError(f"action has {action.shape[1]} values; the playtable takes {ACTION_DIM}")
        _, success, terminated, truncated = self._batch.core.step(action)
        self._ended = terminated[0] or truncated[0]
        reward = 1.0 if success[0] else 0.0
        return _at(self._batch.observe(), 0), reward, terminated[0], truncated[0], self._batch.info(0)

    def render(self):
        if self.render_mode is None:
            return None
        return self._batch.core.render(self.render_camera, self.render_size)[0]


class PlaytableVectorEnv(VectorEnv):
    """``num_envs`` playtables stepped inside Rust, one call per step for the batch
    (``gymnasium.make_vec("disco/Playtable-v0", num_envs=N)``).

    ``reset(seed=s)`` starts episodes ``0 .. N-1`` of the cell seeded ``s`` in environments
    ``0 .. N-1``; an environment whose episode ends is reset on the next ``step`` (gymnasium's
    ``NEXT_STEP`` autoreset) with the next episode number. ``info["episode"]`` says which
    episode each environment runs, which a :class:`disco.Policy` is told with ``reset_row``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 8,
        task: str = "drawer_open",
        obs_type: str = "state",
        render_mode: str | None = "rgb_array",
        early_stop: str = "first-motion",
        horizon: int = 400,
        observation_size: int = 84,
        render_size: int = 256,
        render_camera: str = "static",
    ):
        _check_rendering(render_mode, render_camera)
        self._batch = _Batch(num_envs, task, obs_type, early_stop, horizon, observation_size)
        self.num_envs = num_envs
        self.render_mode = render_mode
        self.render_size = render_size
        self.render_camera = render_camera
        self.single_observation_space = _observation_space(obs_type, observation_size)
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._ended = np.zeros(num_envs, dtype=bool)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        b = self._batch
        mask = (options or {}).get("reset_mask")
        b.reseed(seed, self.np_random, options)
        rows = range(self.num_envs) if mask is None else np.flatnonzero(mask)
        if mask is None:
            b.core.reset_all(b.seed, b.next_episode)
            b.next_episode += self.num_envs
        else:
            for i in rows:
                b.core.reset(int(i), b.seed, b.next_episode)
                b.next_episode += 1
        self._ended[list(rows)] = False
        return b.observe(), self._infos()

    def step(self, actions):
        actions = np.ascontiguousarray(actions, dtype=np.float32)
        b = self._batch
        restart = np.flatnonzero(self._ended)
        _, success, terminated, truncated = b.core.step(actions)
        for i in restart:
            b.core.reset(int(i), b.seed, b.next_episode)
            b.next_episode += 1
        success, terminated, truncated = (np.array(x, dtype=bool) for x in (success, terminated, truncated))
        success[restart] = terminated[restart] = truncated[restart] = False
        self._ended = terminated | truncated
        reward = success.astype(np.float64)
        return b.observe(), reward, terminated, truncated, self._infos()

    def _infos(self) -> dict[str, Any]:
        rows = [self._batch.info(i) for i in range(self.num_envs)]
        infos: dict[str, Any] = {}
        for key in ("is_success", "episode", "steps"):
            infos[key] = np.array([r[key] for r in rows])
            infos["_" + key] = np.ones(self.num_envs, dtype=bool)
        infos["seed"] = self._batch.seed
        return infos

    def render(self):
        if self.render_mode is None:
            return None
        return tuple(self._batch.core.render(self.render_camera, self.render_size))

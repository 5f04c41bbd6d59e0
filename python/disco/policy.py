"""Loaded policies as Python objects with LeRobot's interface.

``disco.Policy.load(run_dir)`` is a trained diffusion policy (a base or a DiSCo student);
``disco.DynaGuide(policy, dynamics_run, goal_examples, ...)`` is the same policy steered
towards a task by DynaGuide, with every guidance setting of the command line and the same
defaults. Both answer ``reset()``, ``select_action(obs)`` and ``predict_action_chunk(obs)``
on one observation or a batch, in any of the playtable environment's observation formats.

The noise each episode's chunks are sampled with comes from the stream ``disco eval`` gives
that episode: ``reset(seed=s)`` starts episode 0 of the cell seeded ``s`` and every later
``reset()`` the next episode (as the environment counts them), so a gymnasium loop over
``PlaytableEnv`` reproduces ``disco eval``'s cell bit for bit.
"""

from __future__ import annotations

import os
from typing import Any, Sequence

import numpy as np

from . import _disco
from ._obs import to_frames


class Policy:
    """A diffusion policy stepped by LeRobot's ``select_action`` (see the module doc)."""

    def __init__(self, core: _disco.PolicyCore):
        self._core = core
        self._seed = 0
        self._next_episode = 0
        self._pending = True

    @classmethod
    def load(
        cls,
        run_dir: str | os.PathLike,
        *,
        task: str | None = None,
        env: Any = None,
        n_action_steps: int | None = None,
        device: str = "cpu",
        weights: str = "f32",
    ) -> "Policy":
        """The newest checkpoint of the run directory ``run_dir`` (or a checkpoint sidecar
        ``step-N.json``), for the playtable or, given ``env`` (a gymnasium environment or
        vector environment of another world), for that environment's observations.
        ``task`` is told to a task-conditioned policy; ``n_action_steps`` overrides the
        actions executed per chunk; ``device`` is ``cpu`` or ``cuda:N``; ``weights="bf16"``
        stores the U-Net's convolution kernels in bf16 (on the CPU: half the bytes a
        one-environment chunk reads, the arithmetic still f32)."""
        playtable, proprio = _target(env)
        core = _disco.PolicyCore(os.fspath(run_dir), task, None, n_action_steps, device, playtable, proprio,
                                 weights)
        return cls(core)

    # LeRobot's interface -------------------------------------------------------------------

    def reset(self, seed: int | None = None, episode: int | None = None) -> None:
        """Forgets the observation history and queued actions. The next call starts episode
        ``episode`` (default: the one after the last) of the cell seeded ``seed`` (default:
        the last seed, 0 at first); a batch of ``N`` rows takes ``N`` consecutive episodes."""
        if seed is not None:
            self._seed, self._next_episode = int(seed), 0
        if episode is not None:
            if int(episode) < 0:
                raise ValueError(f"episode {episode}: give an episode index >= 0")
            self._next_episode = int(episode)
        self._pending = True

    def select_action(self, obs: Any) -> np.ndarray:
        """The action to execute now: ``(7,)`` for one observation, ``(N, 7)`` for a batch.
        A new chunk is sampled when the queued actions run out, for every row at once."""
        frames, single = to_frames(obs, self._core.obs_dim)
        self._start(frames.shape[0])
        actions = self._core.select_action(frames)
        return actions[0] if single else actions

    def predict_action_chunk(self, obs: Any) -> np.ndarray:
        """The actions a chunk sampled now would execute, ``(n_action_steps, 7)`` (or with a
        batch axis first), without touching the queued actions. ``obs`` is a frame (used for
        every one of the ``n_obs_steps`` frames, as after a reset) or a history
        ``(N, n_obs_steps, 32)``, oldest first."""
        history = np.asarray(obs, dtype=np.float32) if not isinstance(obs, dict) else None
        if history is not None and history.ndim == 3:
            rows, single = history.shape[0], False
        else:
            frames, single = to_frames(obs, self._core.obs_dim)
            rows = frames.shape[0]
            history = np.repeat(frames[:, None, :], self.n_obs_steps, axis=1)
        self._start(rows)
        chunk = self._core.predict_action_chunk(np.ascontiguousarray(history))
        return chunk[0] if single else chunk

    def reset_row(self, row: int, episode: int) -> None:
        """Starts episode ``episode`` in row ``row`` alone, as a vector environment's autoreset
        does (``info["episode"]`` says which)."""
        self._core.reset_row(int(row), self._seed, int(episode))

    # What it is -----------------------------------------------------------------------------

    @property
    def n_obs_steps(self) -> int:
        """Observation frames each chunk is conditioned on."""
        return self._core.n_obs_steps

    @property
    def n_action_steps(self) -> int:
        """Actions executed from each chunk."""
        return self._core.n_action_steps

    @property
    def horizon(self) -> int:
        """Steps of each sampled chunk."""
        return self._core.horizon

    @property
    def label(self) -> str:
        return self._core.label

    @property
    def checkpoint(self) -> str:
        return str(self._core.checkpoint)

    @property
    def step(self) -> int:
        """Training updates behind the checkpoint."""
        return self._core.step

    @property
    def digest(self) -> str:
        """SHA-256 of the inference tensors, as evaluation cells record it."""
        return self._core.digest

    @property
    def guided(self) -> bool:
        return self._core.guided

    @property
    def obs_dim(self) -> int:
        """Values of one observation frame (``observation.state`` then
        ``observation.environment_state``)."""
        return self._core.obs_dim

    @property
    def action_dim(self) -> int:
        return self._core.action_dim

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.label!r}, step {self.step})"

    def _start(self, rows: int) -> None:
        if self._pending or rows != self._core.rows:
            if not self._pending:
                raise ValueError(
                    f"observation has {rows} rows but the episode began with {self._core.rows}: "
                    "call reset() before changing the batch size"
                )
            self._core.reset(self._seed, self._next_episode, rows)
            self._next_episode += rows
            self._pending = False


def _target(env: Any) -> tuple[bool, int | None]:
    """Whether ``env`` is the playtable (None is), and otherwise the width of its
    ``agent_pos`` (``observation.state``) when its observations are a dict that says."""
    if env is None:
        return True, None
    from .envs import PlaytableEnv, PlaytableVectorEnv

    unwrapped = getattr(env, "unwrapped", env)
    if isinstance(unwrapped, (PlaytableEnv, PlaytableVectorEnv)):
        return True, None
    space = getattr(env, "single_observation_space", None) or env.observation_space
    for key in ("agent_pos", "observation.state"):
        if hasattr(space, "spaces") and key in space.spaces:
            return False, int(np.prod(space.spaces[key].shape))
    return False, None


def guide_settings(
    dynamics: str | os.PathLike,
    examples: str | os.PathLike,
    *,
    scale: float | None = None,
    target_rms: float | None = None,
    alpha: float | None = None,
    repeats: int | None = None,
    negatives: Sequence[str] = (),
    all_other_negatives: bool = False,
    max_examples: int | None = None,
) -> dict[str, Any]:
    """DynaGuide's settings as the extension takes them (None: the task's preset)."""
    return {
        "dynamics": os.fspath(dynamics),
        "examples": os.fspath(examples),
        "scale": scale,
        "target_rms": target_rms,
        "alpha": alpha,
        "repeats": repeats,
        "negatives": list(negatives),
        "all_other_negatives": bool(all_other_negatives),
        "max_examples": max_examples,
    }


class DynaGuide(Policy):
    """``policy`` steered towards ``task`` by DynaGuide: the dynamics model of the run
    directory ``dynamics`` scores each denoising step against the goal examples ``examples``
    (a ``goal_examples.json``), and its gradient is added during DDIM denoising.

    Every setting left None takes the task's preset, as ``disco eval --guide`` does: guidance
    ``scale`` (1.5) or a ``target_rms`` per-step size instead, the log-sum-exp sharpness
    ``alpha`` (30), ``repeats`` M (4), behaviours steered away from (``negatives``, or
    ``all_other_negatives``) and ``max_examples`` goal examples.

    For another environment (``env``), ``task`` is the label of the goal examples to steer
    towards, and settings left None take DynaGuide's defaults (scale 1.5, α 30, M 4).
    ``weights="bf16"`` stores the base policy's U-Net kernels in bf16, as in ``Policy.load``.
    """

    def __init__(
        self,
        policy: Policy | str | os.PathLike,
        dynamics: str | os.PathLike,
        examples: str | os.PathLike,
        *,
        task: str,
        env: Any = None,
        scale: float | None = None,
        target_rms: float | None = None,
        alpha: float | None = None,
        repeats: int | None = None,
        negatives: Sequence[str] = (),
        all_other_negatives: bool = False,
        max_examples: int | None = None,
        n_action_steps: int | None = None,
        device: str = "cpu",
        weights: str = "f32",
    ):
        path = policy.checkpoint if isinstance(policy, Policy) else os.fspath(policy)
        guide = guide_settings(
            dynamics,
            examples,
            scale=scale,
            target_rms=target_rms,
            alpha=alpha,
            repeats=repeats,
            negatives=negatives,
            all_other_negatives=all_other_negatives,
            max_examples=max_examples,
        )
        playtable, proprio = _target(env)
        super().__init__(_disco.PolicyCore(path, task, guide, n_action_steps, device, playtable, proprio,
                                           weights))

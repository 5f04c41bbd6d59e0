"""Rollouts of a disco policy in any gymnasium environment: what ``disco.evaluate`` and
``disco.collect`` run when given ``env=``.

The environment is a callable that makes one (``lambda: gym.make(...)``), an environment,
or a vector environment (its N sub-environments run N episodes side by side, one batched
policy call per step). Episode ``e`` of the cell seeded ``s`` resets its environment with a
seed drawn from ``(s, e)`` and draws its policy noise from the stream ``disco eval`` gives
that episode, so a cell is reproducible. Success is ``info["is_success"]``, the strict
predicate gymnasium environments report; an episode ends at its environment's
``terminated`` / ``truncated``, at ``horizon`` steps, or ``after_success`` steps after its
first success (None: as the environment says).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from gymnasium.vector import VectorEnv

from ._obs import to_frames


def reset_seed(seed: int, episode: int) -> int:
    """The environment seed of episode ``episode`` of the cell seeded ``seed``."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1, dtype=np.uint32)[0])


@dataclass
class Episode:
    """One episode's outcome, and its frames and actions when recorded."""

    episode: int
    success: bool = False
    steps: int = 0
    steps_to_success: int | None = None
    frames: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    chunks: list[int] = field(default_factory=list)

    def outcome(self) -> dict[str, Any]:
        return {
            "episode": self.episode,
            "success": self.success,
            "steps": self.steps,
            "steps_to_success": self.steps_to_success,
        }


def _success(info: dict, rows: int) -> np.ndarray:
    value = info.get("is_success", np.zeros(rows, dtype=bool))
    return np.broadcast_to(np.asarray(value, dtype=bool), (rows,))


def run(
    policy,
    env: Any,
    *,
    episodes: int,
    seed: int,
    horizon: int,
    after_success: int | None = None,
    record: bool = False,
) -> list[Episode]:
    """``episodes`` episodes of ``policy`` in ``env`` (see the module doc)."""
    env = env if hasattr(env, "step") else env()
    vector = isinstance(getattr(env, "unwrapped", env), VectorEnv) or hasattr(env, "num_envs")
    width = env.num_envs if vector else 1
    out: list[Episode] = []
    for first in range(0, episodes, width):
        rows = min(width, episodes - first)
        seeds = [reset_seed(seed, first + i) for i in range(width)]
        obs, info = env.reset(seed=seeds if vector else seeds[0])
        policy.reset(seed=seed, episode=first)
        wave = [Episode(first + i) for i in range(rows)]
        running = np.ones(rows, dtype=bool)
        executed = policy.n_action_steps
        for t in range(horizon):
            frames, _ = to_frames(obs, policy.obs_dim)
            frames = frames if vector else frames[:1]
            actions = np.atleast_2d(policy.select_action(frames))
            for i in np.flatnonzero(running):
                ep = wave[i]
                if record:
                    ep.frames.append(frames[i].copy())
                    ep.actions.append(actions[i].copy())
                    ep.chunks.append(t // executed)
            obs, _, terminated, truncated, info = env.step(actions if vector else actions[0])
            success = _success(info, width)[:rows]
            ended = np.atleast_1d(np.asarray(terminated) | np.asarray(truncated))[:rows]
            for i in np.flatnonzero(running):
                ep = wave[i]
                ep.steps += 1
                if success[i] and not ep.success:
                    ep.success, ep.steps_to_success = True, ep.steps
                done_after = after_success is not None and ep.success and ep.steps >= ep.steps_to_success + after_success
                if ended[i] or done_after:
                    running[i] = False
            if not running.any():
                break
        out.extend(wave)
    return out

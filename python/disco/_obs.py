"""Observations in any of an environment's formats, as the policy's frames.

A disco policy reads one frame per step: ``observation.state`` (gymnasium's ``agent_pos``)
then ``observation.environment_state`` (``environment_state``); on the playtable 8 + 24
values. Users hand it whatever their environment gives: a flat array, a dict with
gymnasium keys, or a dict with LeRobot keys, single or batched.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from . import _disco

#: (name, start, end) of each playtable feature in a frame, in frame order.
FEATURES = tuple(_disco.Playtables.features())
FRAME_DIM = FEATURES[-1][2]
STATE_DIM = FEATURES[0][2] - FEATURES[0][1]
ENV_STATE_DIM = FEATURES[1][2] - FEATURES[1][1]

#: The gymnasium key of each LeRobot feature (gym-pusht's names), in frame order.
GYM_KEYS = {"observation.state": "agent_pos", "observation.environment_state": "environment_state"}


def _part(obs: Mapping[str, Any], lerobot: str) -> np.ndarray | None:
    for key in (GYM_KEYS[lerobot], lerobot):
        if key in obs:
            return np.asarray(obs[key], dtype=np.float32)
    return None


def to_frames(obs: Any, frame_dim: int = FRAME_DIM) -> tuple[np.ndarray, bool]:
    """``obs`` as a C-contiguous ``rows × frame_dim`` float32 array, and whether it was one
    observation (no batch axis). Raises ``ValueError`` naming what is wrong."""
    if isinstance(obs, Mapping):
        parts = [p for p in (_part(obs, name) for name in GYM_KEYS) if p is not None]
        if not parts or _part(obs, "observation.state") is None:
            have = ", ".join(sorted(map(str, obs.keys()))) or "nothing"
            raise ValueError(
                "a disco policy reads agent_pos and environment_state (or LeRobot's "
                f"observation.state and observation.environment_state); the observation has {have} "
                "(make the environment with obs_type='state' or 'environment_state_agent_pos')"
            )
        single = parts[0].ndim == 1
        for name, p in zip(GYM_KEYS.values(), parts):
            if p.ndim not in (1, 2) or (p.ndim == 1) != single:
                raise ValueError(f"{name} has shape {p.shape}; expected (n,) or (batch, n)")
        frames = np.concatenate([np.atleast_2d(p) for p in parts], axis=1)
        what = "agent_pos + environment_state"
    else:
        frames = np.asarray(obs, dtype=np.float32)
        single = frames.ndim == 1
        what = "observation"
    shape = frames.shape
    frames = np.atleast_2d(frames)
    if frames.ndim != 2 or frames.shape[-1] != frame_dim:
        raise ValueError(
            f"{what} has shape {shape}; expected "
            f"({frame_dim},) or (batch, {frame_dim}) (agent_pos then environment_state), or a "
            "dict of agent_pos and environment_state"
        )
    return np.ascontiguousarray(frames, dtype=np.float32), single


def split(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Playtable frames (``... × 32``) as the gymnasium dict of ``agent_pos`` and
    ``environment_state``."""
    return {GYM_KEYS[name]: frames[..., start:end].copy() for name, start, end in FEATURES}

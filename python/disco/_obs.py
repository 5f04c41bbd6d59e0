"""Observations in any of the environment's formats, as the policy's frames.

A disco policy reads one frame of 32 values per step: the 8 proprio values
(``agent_pos``, LeRobot's ``observation.state``) then the 24 scene values
(``environment_state``, LeRobot's ``observation.environment_state``). Users
hand it whatever their environment gives: the flat ``state`` observation,
a dict with gymnasium keys, or a dict with LeRobot keys, single or batched.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from . import _disco

#: (name, start, end) of each feature in a frame, in frame order.
FEATURES = tuple(_disco.Playtables.features())
FRAME_DIM = FEATURES[-1][2]
STATE_DIM = FEATURES[0][2] - FEATURES[0][1]
ENV_STATE_DIM = FEATURES[1][2] - FEATURES[1][1]

#: The gymnasium key of each LeRobot feature (gym-pusht's names).
GYM_KEYS = {"observation.state": "agent_pos", "observation.environment_state": "environment_state"}


def _part(obs: Mapping[str, Any], lerobot: str) -> np.ndarray | None:
    for key in (GYM_KEYS[lerobot], lerobot):
        if key in obs:
            return np.asarray(obs[key], dtype=np.float32)
    return None


def to_frames(obs: Any) -> tuple[np.ndarray, bool]:
    """``obs`` as a C-contiguous ``rows × 32`` float32 array, and whether it was one
    observation (no batch axis). Raises ``ValueError`` naming what is wrong."""
    if isinstance(obs, Mapping):
        parts = [_part(obs, name) for name, _, _ in FEATURES]
        if any(p is None for p in parts):
            have = ", ".join(sorted(map(str, obs.keys()))) or "nothing"
            raise ValueError(
                "a disco policy reads agent_pos and environment_state (or LeRobot's "
                f"observation.state and observation.environment_state); the observation has {have} "
                "(make the environment with obs_type='state' or 'environment_state_agent_pos')"
            )
        single = parts[0].ndim == 1
        for (name, start, end), p in zip(FEATURES, parts):
            want = end - start
            if p.ndim not in (1, 2) or p.shape[-1] != want or (p.ndim == 1) != single:
                raise ValueError(
                    f"{GYM_KEYS[name]} has shape {p.shape}; expected ({want},) or (batch, {want})"
                )
        frames = np.concatenate([np.atleast_2d(p) for p in parts], axis=1)
    else:
        frames = np.asarray(obs, dtype=np.float32)
        if frames.ndim not in (1, 2) or frames.shape[-1] != FRAME_DIM:
            raise ValueError(
                f"observation has shape {frames.shape}; expected ({FRAME_DIM},) or (batch, {FRAME_DIM}) "
                "(agent_pos then environment_state), or a dict of agent_pos and environment_state"
            )
        single = frames.ndim == 1
        frames = np.atleast_2d(frames)
    return np.ascontiguousarray(frames, dtype=np.float32), single


def split(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Frames (``... × 32``) as the gymnasium dict of ``agent_pos`` and ``environment_state``."""
    return {GYM_KEYS[name]: frames[..., start:end].copy() for name, start, end in FEATURES}

"""DiSCo: steer diffusion policies with DynaGuide, then consolidate the steering into an
unguided student.

A Python face over the Rust library:

* ``gymnasium.make("disco/Playtable-v0", task=...)`` and ``gymnasium.make_vec(...)``: the
  CALVIN-like playtable (:class:`PlaytableEnv`, :class:`PlaytableVectorEnv`);
* :class:`Policy` and :class:`DynaGuide`: trained policies, unguided or steered, with
  LeRobot's ``reset`` / ``select_action`` / ``predict_action_chunk``;
* :func:`play`, :func:`train_policy`, :func:`train_dynamics`, :func:`collect`,
  :func:`distill`, :func:`evaluate`, :func:`pipeline`: the stages of ``disco``'s command line;
* :func:`serve`, :class:`RemotePolicy`, :class:`RobotClient`: a policy behind ``disco serve``'s
  gRPC server, stepped synchronously or by an asynchronous robot client;
* :class:`Dataset`: a LeRobot v3 dataset read into numpy arrays; :func:`write_dataset`
  writes one from arrays (another environment's play data).

Errors from Rust carry the command line's one-line messages: bad arguments raise
``ValueError``, failed stages and bad files :class:`DiscoError`.
"""

from __future__ import annotations

import gymnasium as _gym

from . import _disco
from ._disco import DiscoError, RemoteError, __version__
from .dataset import Dataset, write_dataset
from .envs import PlaytableEnv, PlaytableVectorEnv
from .policy import DynaGuide, Policy
from . import remote
from .remote import RemotePolicy, RobotClient, Server, serve
from .stages import collect, distill, evaluate, pipeline, play, train_dynamics, train_policy


def tasks() -> list[str]:
    """Every playtable task, in the order ``disco`` lists them."""
    return list(_disco.tasks())


if "disco/Playtable-v0" not in _gym.registry:
    _gym.register(
        id="disco/Playtable-v0",
        entry_point="disco.envs:PlaytableEnv",
        vector_entry_point="disco.envs:PlaytableVectorEnv",
        max_episode_steps=None,
    )

__all__ = [
    "Dataset",
    "DiscoError",
    "DynaGuide",
    "PlaytableEnv",
    "PlaytableVectorEnv",
    "Policy",
    "RemoteError",
    "RemotePolicy",
    "RobotClient",
    "Server",
    "__version__",
    "collect",
    "distill",
    "evaluate",
    "pipeline",
    "play",
    "serve",
    "tasks",
    "train_dynamics",
    "train_policy",
    "write_dataset",
]

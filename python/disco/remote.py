"""Policies behind a ``disco serve`` policy server (gRPC, ``disco.serve.v1``).

* :func:`serve` starts a server in this process (the same as ``disco serve``) and returns a
  handle with its ``address``.
* :class:`RemotePolicy` is a served policy with a local policy's ``reset`` /
  ``select_action`` / ``predict_action_chunk``: synchronous, one call per step. Driven over the
  same resets it gives ``disco eval``'s actions bit for bit, as :class:`disco.Policy` does.
* :class:`RobotClient` is the asynchronous client for a robot: it executes actions at the
  control rate from a queue, streams every observation to the server, and asks for the next
  chunk while the queue still holds ``chunk_size_threshold`` of a chunk (LeRobot's async
  inference idea), merging the overlap of old and new chunks as ``aggregate`` says.

Every payload is a protobuf message; nothing is pickled.
"""

from __future__ import annotations

import os
import time
import uuid
from typing import Any, Callable

import numpy as np

from . import _disco
from ._disco import RemoteError
from ._obs import to_frames
from .policy import guide_settings


class Server:
    """A policy server running in this process (see :func:`serve`)."""

    def __init__(self, core: _disco.ServerCore):
        self._core = core

    @property
    def address(self) -> str:
        """``host:port`` it listens on."""
        return self._core.address

    @property
    def label(self) -> str:
        return self._core.label

    def stop(self) -> None:
        """Stops accepting, answers the calls in flight, and waits for the server to end."""
        self._core.stop()

    def __enter__(self) -> "Server":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def serve(
    run_dir: str | os.PathLike,
    *,
    task: str | None = None,
    dynamics: str | os.PathLike | None = None,
    examples: str | os.PathLike | None = None,
    n_action_steps: int | None = None,
    addr: str = "127.0.0.1:0",
    batch_window_ms: float = 2.0,
    max_batch: int = 64,
    queue: int = 256,
    token_file: str | os.PathLike | None = None,
    device: str = "cpu",
    weights: str = "f32",
    **guidance: Any,
) -> Server:
    """Serves the policy in ``run_dir`` on ``addr`` (port 0: a free port) from a thread of
    this process, as ``disco serve`` would; DynaGuide-steered towards ``task`` when
    ``dynamics`` and ``examples`` are given (with ``disco.DynaGuide``'s settings as keywords);
    ``weights="bf16"`` as in ``disco.Policy.load``. Use it as a context manager, or call
    ``stop()``."""
    guide = None
    if dynamics is not None or examples is not None:
        if dynamics is None or examples is None:
            raise ValueError("DynaGuide needs both dynamics= and examples=")
        guide = guide_settings(dynamics, examples, **guidance)
    elif guidance:
        raise TypeError(f"guidance settings {sorted(guidance)} need dynamics= and examples=")
    core = _disco.ServerCore(
        os.fspath(run_dir), task, guide, n_action_steps, device, True, None, addr,
        float(batch_window_ms), int(max_batch), int(queue),
        None if token_file is None else os.fspath(token_file), weights,
    )
    return Server(core)


def _connect(addr: str, token: str | None, ca_cert: Any, domain: str | None,
             timeout: float | None) -> _disco.RemoteCore:
    return _disco.RemoteCore(addr, token, None if ca_cert is None else os.fspath(ca_cert), domain,
                             timeout)


class RemotePolicy:
    """A served policy stepped synchronously (see the module doc). ``token`` is the server's
    bearer token; ``ca_cert`` a PEM file to trust for TLS; ``timeout`` a deadline in seconds
    for every call."""

    def __init__(self, addr: str, *, token: str | None = None, ca_cert: str | os.PathLike | None = None,
                 domain: str | None = None, timeout: float | None = None):
        self._core = _connect(addr, token, ca_cert, domain, timeout)
        self.info: dict[str, Any] = self._core.info()
        self._name = uuid.uuid4().hex[:12]
        self._seed, self._next_episode = 0, 0
        self._ids: list[str] = []
        self._pending = True
        self._t = np.zeros(0, dtype=np.int64)
        self._queue: list[list[np.ndarray]] = []

    def reset(self, seed: int | None = None, episode: int | None = None) -> None:
        """Starts new episodes on the server at the next call, as :meth:`disco.Policy.reset`
        does: episode ``episode`` (default: the one after the last) of the cell seeded
        ``seed``, a batch of ``N`` rows taking ``N`` consecutive episodes."""
        if seed is not None:
            self._seed, self._next_episode = int(seed), 0
        if episode is not None:
            self._next_episode = int(episode)
        self._pending = True

    def select_action(self, obs: Any) -> np.ndarray:
        """The action to execute now, ``(action_dim,)`` or ``(N, action_dim)``: rows whose
        queue ran dry get a chunk (in one batched server call), the others only record their
        observation."""
        frames, single = to_frames(obs, self.info["obs_dim"])
        self._start(frames.shape[0])
        needy = [i for i, q in enumerate(self._queue) if not q]
        rest = [i for i, q in enumerate(self._queue) if q]
        if rest:
            self._core.observe([self._ids[i] for i in rest], [int(self._t[i]) for i in rest],
                               np.ascontiguousarray(frames[rest]))
        if needy:
            chunks = self._core.predict([self._ids[i] for i in needy], [int(self._t[i]) for i in needy],
                                        np.ascontiguousarray(frames[needy]))
            for i, chunk in zip(needy, chunks):
                self._queue[i] = list(chunk)
        self._t += 1
        actions = np.stack([q.pop(0) for q in self._queue])
        return actions[0] if single else actions

    def predict_action_chunk(self, obs: Any) -> np.ndarray:
        """Records ``obs`` in each row's history and returns the chunk the server draws from
        it, ``(n_action_steps, action_dim)`` (or with a batch axis first); the queued actions
        are left as they are."""
        frames, single = to_frames(obs, self.info["obs_dim"])
        self._start(frames.shape[0])
        rows = range(frames.shape[0])
        chunks = self._core.predict(self._ids, [int(self._t[i]) for i in rows], frames)
        self._t += 1
        return chunks[0] if single else chunks

    @property
    def n_obs_steps(self) -> int:
        return self.info["n_obs_steps"]

    @property
    def n_action_steps(self) -> int:
        return self.info["n_action_steps"]

    @property
    def label(self) -> str:
        return self.info["label"]

    @property
    def guided(self) -> bool:
        return self.info["guided"]

    def close(self) -> None:
        """Ends this client's episodes on the server."""
        if self._ids:
            self._core.end(self._ids)
            self._ids = []

    def __repr__(self) -> str:
        return f"RemotePolicy({self.label!r}, n_action_steps {self.n_action_steps})"

    def _start(self, rows: int) -> None:
        if not self._pending and rows == len(self._ids):
            return
        if not self._pending:
            raise ValueError(
                f"observation has {rows} rows but the episode began with {len(self._ids)}: "
                "call reset() before changing the batch size"
            )
        self.close()
        self._ids = [f"{self._name}-{self._next_episode + i}" for i in range(rows)]
        self._core.reset(self._ids, self._seed, self._next_episode)
        self._next_episode += rows
        self._t = np.zeros(rows, dtype=np.int64)
        self._queue = [[] for _ in range(rows)]
        self._pending = False


def drive(env: Any, robot: "RobotClient", *, hz: float = 30.0, seed: int | None = None,
          options: dict | None = None) -> tuple[dict, dict]:
    """Runs one episode of the gymnasium environment ``env`` with ``robot`` at ``hz`` control
    steps per second of wall time, as a robot would (the policy's latency hides behind
    execution or shows as late ticks). Returns the final ``info`` and the episode's stats
    (``robot.stats`` plus ``late_ticks`` and ``wall_s``)."""
    obs, info = env.reset(seed=seed, options=options)
    robot.reset(seed=info.get("seed", 0 if seed is None else seed), episode=info.get("episode", 0))
    period, late, done = 1.0 / hz, 0, False
    start = tick = time.perf_counter()
    while not done:
        obs, _, terminated, truncated, info = env.step(robot.step(obs))
        done = terminated or truncated
        tick += period
        pause = tick - time.perf_counter()
        late += pause < 0
        time.sleep(max(0.0, pause))
    return info, {**robot.stats, "late_ticks": late, "wall_s": time.perf_counter() - start}


#: How a new chunk's actions are merged with the queued ones for the same timesteps.
AGGREGATES: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "latest": lambda old, new: new,
    "oldest": lambda old, new: old,
    "average": lambda old, new: 0.5 * (old + new),
    "weighted": lambda old, new: 0.3 * old + 0.7 * new,
}


class RobotClient:
    """The asynchronous robot-side client (see the module doc) for one episode at a time.

    ``step(obs)`` is called once per control step at the robot's rate and returns the action
    to execute now. Every observation is streamed to the server (so its history is the
    robot's), and when the queue holds at most ``chunk_size_threshold × n_action_steps``
    actions and no chunk is in flight, the observation asks for a chunk, drawn while the robot
    goes on executing. A chunk for timestep ``s`` covers ``s, s+1, ...``: actions for steps
    already executed are dropped, overlapping ones merged by ``aggregate`` (``latest``,
    ``oldest``, ``average``, ``weighted``). When the queue runs dry the robot waits for the
    chunk in flight: ``stats["starved"]`` counts those steps."""

    def __init__(self, addr: str, *, token: str | None = None, ca_cert: str | os.PathLike | None = None,
                 domain: str | None = None, chunk_size_threshold: float = 0.5,
                 aggregate: str = "latest", wait_timeout: float = 5.0):
        if aggregate not in AGGREGATES:
            raise ValueError(f"aggregate={aggregate!r}: one of {', '.join(AGGREGATES)}")
        if not 0.0 <= chunk_size_threshold <= 1.0:
            raise ValueError(f"chunk_size_threshold={chunk_size_threshold}: between 0 and 1")
        self._core = _connect(addr, token, ca_cert, domain, None)
        self.info: dict[str, Any] = self._core.info()
        self._session = self._core.session()
        self._merge = AGGREGATES[aggregate]
        self._threshold = chunk_size_threshold
        self._wait = wait_timeout
        self._name = uuid.uuid4().hex[:12]
        self._episode_id = ""
        self.stats: dict[str, Any] = {}

    def reset(self, seed: int = 0, episode: int = 0) -> None:
        """Starts episode ``episode`` of the cell seeded ``seed`` (its noise stream)."""
        self._episode_id = f"{self._name}-{seed}-{episode}"
        self._session.reset(self._episode_id, int(seed), int(episode))
        self._t = 0
        self._actions: dict[int, np.ndarray] = {}
        self._in_flight: int | None = None
        self.stats = {"chunks": 0, "starved": 0, "latency_us": [], "batch_sizes": []}

    def step(self, obs: Any) -> np.ndarray:
        """The action for this control step, given the observation now."""
        frames, single = to_frames(obs, self.info["obs_dim"])
        if not single:
            raise ValueError("RobotClient steps one robot: give one observation")
        self._drain(0.0)
        queued = sum(1 for t in self._actions if t >= self._t)
        ask = self._in_flight is None and queued <= self._threshold * self.info["n_action_steps"]
        self._session.send(self._episode_id, self._t, frames[0], time.time(), ask)
        if ask:
            self._in_flight = self._t
        while self._t not in self._actions:
            if self._in_flight is None:
                raise RemoteError("no chunk covers this step and none is in flight")
            self.stats["starved"] += 1
            self._drain(self._wait, block=True)
        action = self._actions.pop(self._t)
        self._t += 1
        return action

    def _drain(self, timeout: float, block: bool = False) -> None:
        """Merges the chunks that have arrived (waiting up to ``timeout`` for one if
        ``block``)."""
        while True:
            got = self._session.recv(timeout if block else 0.0)
            if got is None:
                if block:
                    raise RemoteError(f"no chunk within {timeout} s")
                return
            block = False
            episode_id, start, actions, latency_us, batch = got
            if episode_id != self._episode_id:
                continue
            self._in_flight = None
            self.stats["chunks"] += 1
            self.stats["latency_us"].append(latency_us)
            self.stats["batch_sizes"].append(batch)
            for k, action in enumerate(actions):
                t = start + k
                if t < self._t:
                    continue
                self._actions[t] = self._merge(self._actions[t], action) if t in self._actions else action

"""A LeRobot v3 dataset (what ``disco play`` and ``disco collect`` write) as numpy arrays."""

from __future__ import annotations

import os

import numpy as np

from . import _disco


class Dataset:
    """The dataset at ``root`` (the directory holding ``meta/info.json``).

    ``dataset["observation.state"]`` is a ``frames × dim`` array of a vector feature;
    :meth:`images` decodes frames of a camera feature; :attr:`episodes` and
    :attr:`segments` say where each episode and labelled behaviour lies."""

    def __init__(self, root: str | os.PathLike):
        self._core = _disco.DatasetCore(os.fspath(root))

    @property
    def features(self) -> dict[str, tuple[str, int]]:
        """Each feature's dtype (``float32``, ``int64``, ``image``) and values per frame."""
        return {name: (dtype, dim) for name, dtype, dim in self._core.features()}

    def __getitem__(self, feature: str) -> np.ndarray:
        return self._core.column(feature)

    def __len__(self) -> int:
        return self._core.num_frames

    def images(self, feature: str, start: int = 0, end: int | None = None) -> np.ndarray:
        """Frames ``start:end`` of the image feature ``feature``: ``frames × H × W × 3``."""
        return self._core.images(feature, start, len(self) if end is None else end)

    @property
    def episodes(self) -> np.ndarray:
        """``episodes × 2``: each episode's first frame and one past its last."""
        return self._core.episodes()

    @property
    def num_episodes(self) -> int:
        return self._core.num_episodes

    @property
    def tasks(self) -> list[str]:
        return self._core.tasks()

    @property
    def task_index(self) -> np.ndarray:
        """Each frame's index into :attr:`tasks`."""
        return self._core.task_index()

    @property
    def timestamps(self) -> np.ndarray:
        return self._core.timestamps()

    @property
    def segments(self) -> np.ndarray:
        """``segments × 4``: episode, label index (into :attr:`segment_labels`), first frame
        and one past the last frame of each labelled behaviour."""
        return self._core.segments()

    @property
    def segment_labels(self) -> list[str]:
        return self._core.segment_labels()

    @property
    def fps(self) -> int:
        return self._core.fps

    def __repr__(self) -> str:
        return f"Dataset({self._core.root!r}: {self.num_episodes} episodes, {len(self)} frames)"


def write_dataset(
    path: str | os.PathLike,
    episodes: list[dict],
    *,
    fps: int = 30,
    robot_type: str | None = None,
    heldout: list[int] | None = None,
    goal_examples: int = 0,
    seed: int = 0,
    overwrite: bool = False,
) -> Dataset:
    """Writes ``episodes`` as a LeRobot v3 dataset at ``path``, all or nothing, and returns it.

    Each episode is a dict of ``frames × dim`` arrays by feature name (for a policy:
    ``observation.state``, ``observation.environment_state`` and ``action``), with
    optionally ``task`` (its task string) and ``segments`` (``[(label, first_frame), ...]``
    from frame 0: the labelled behaviours goal examples are drawn from). ``heldout`` episodes
    are held out in the split file (``disco train`` trains on the rest), and ``goal_examples``
    per segment label are drawn from them for DynaGuide.
    """
    rows = []
    for e, ep in enumerate(episodes):
        ep = dict(ep)
        task = str(ep.pop("task", "play"))
        segments = [(str(label), int(start)) for label, start in ep.pop("segments", [])]
        features = [(name, np.ascontiguousarray(values, dtype=np.float32)) for name, values in ep.items()]
        for name, values in features:
            if values.ndim != 2:
                raise ValueError(f"episode {e}: {name} has shape {values.shape}; give frames × dim")
        rows.append({"features": features, "task": task, "segments": segments})
    _disco.write_dataset(os.fspath(path), rows, fps, robot_type, heldout, goal_examples, seed, overwrite)
    return Dataset(path)

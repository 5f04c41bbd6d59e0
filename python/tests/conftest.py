"""A tiny play dataset, policy and dynamics model, trained once for the whole session
through the Python stages (the sizes of ``.ci/run``'s smoke run)."""

from __future__ import annotations

import pytest

import disco


@pytest.fixture(scope="session")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    play = root / "play"
    summary = disco.play(play, episodes=6, heldout=0.5, goal_examples=1, seed=0, progress=False)
    disco.train_policy(play, root / "policy", steps=2, batch_size=8, progress=False)
    disco.train_dynamics(play, root / "dyn", steps=2, batch_size=8, progress=False)
    return {"root": root, "play": play, "policy": root / "policy", "dyn": root / "dyn", "summary": summary}

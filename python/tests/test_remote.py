"""A policy behind the gRPC server: the synchronous client is ``disco eval`` bitwise; the
asynchronous robot client drives the playtable at 30 Hz; refusals arrive as exceptions with
the server's status code."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import numpy as np
import pytest

import disco
from test_policy import EPISODES, HORIZON, SEED, check_same_as_cell, gym_rollouts


def test_the_synchronous_client_is_disco_eval_bitwise(runs, tmp_path):
    [cell] = disco.evaluate(runs["policy"], "drawer_open", tmp_path / "eval", seeds=[SEED],
                            episodes=EPISODES, horizon=HORIZON, parallel_envs=1,
                            record=tmp_path / "rec", progress=False)
    recorded = disco.Dataset(next((tmp_path / "rec").iterdir()))
    with disco.serve(runs["policy"], task="drawer_open") as server:
        remote = disco.RemotePolicy(server.address)
        assert remote.info["protocol"] == "disco.serve.v1"
        assert remote.n_action_steps == disco.Policy.load(runs["policy"]).n_action_steps
        check_same_as_cell(cell, recorded, gym_rollouts(remote, "first-motion"))


def test_a_served_dynaguide_teacher_is_disco_eval_bitwise(runs, tmp_path):
    guide = {"dynamics": runs["dyn"], "examples": runs["play"], "repeats": 2}
    [cell] = disco.evaluate(runs["policy"], "drawer_open", tmp_path / "eval", seeds=[SEED],
                            episodes=EPISODES, horizon=HORIZON, parallel_envs=1, guide=guide,
                            record=tmp_path / "rec", progress=False)
    recorded = disco.Dataset(next((tmp_path / "rec").iterdir()))
    with disco.serve(runs["policy"], task="drawer_open", dynamics=runs["dyn"],
                     examples=runs["play"], repeats=2) as server:
        remote = disco.RemotePolicy(server.address)
        assert remote.guided and remote.label.endswith("+dynaguide")
        check_same_as_cell(cell, recorded, gym_rollouts(remote, "first-motion"))


def test_a_batch_of_rows_is_answered_in_one_server_batch(runs):
    with disco.serve(runs["policy"], batch_window_ms=50) as server:
        remote = disco.RemotePolicy(server.address)
        remote.reset(seed=0)
        actions = remote.select_action(np.zeros((4, 32), dtype=np.float32))
        assert actions.shape == (4, 7)
        assert np.isfinite(actions).all()


@pytest.mark.parametrize("aggregate", ["latest", "average"])
def test_the_robot_client_drives_the_playtable_at_30_hz(runs, aggregate):
    env = disco.PlaytableEnv(task="drawer_open", horizon=45)
    with disco.serve(runs["policy"], task="drawer_open") as server:
        robot = disco.RobotClient(server.address, chunk_size_threshold=0.5, aggregate=aggregate)
        info, stats = disco.remote.drive(env, robot, hz=30, seed=SEED)
    steps = info["steps"]
    assert stats["chunks"] >= steps // robot.info["n_action_steps"]
    # The chunk for the next actions is drawn while the robot executes the current ones.
    assert stats["starved"] <= 1, stats
    assert stats["wall_s"] == pytest.approx(steps / 30, rel=0.25)


def test_refusals_carry_the_status_code(runs, tmp_path):
    token = tmp_path / "token"
    token.write_text("open-sesame\n")
    token.chmod(0o600)
    with disco.serve(runs["policy"], token_file=token) as server:
        with pytest.raises(disco.RemoteError) as refused:
            disco.RemotePolicy(server.address)
        assert refused.value.code == "UNAUTHENTICATED"
        remote = disco.RemotePolicy(server.address, token="open-sesame")
        remote.reset(seed=0)
        remote.select_action(np.zeros(32, dtype=np.float32))
        bad = np.zeros(32, dtype=np.float32)
        bad[3] = np.nan
        with pytest.raises(disco.RemoteError) as nan:
            remote.select_action(bad)
        assert nan.value.code == "INVALID_ARGUMENT"
        assert "state[3] is NaN" in str(nan.value)
        with pytest.raises(ValueError):
            remote.select_action(np.zeros(31, dtype=np.float32))
    with pytest.raises(disco.RemoteError) as gone:
        disco.RemotePolicy(server.address, token="open-sesame")
    assert gone.value.code == "UNAVAILABLE"


def test_the_serving_example_runs(runs, monkeypatch, capsys):
    example = Path(__file__).parents[1] / "examples" / "serve_playtable.py"
    monkeypatch.setattr(sys, "argv", [str(example), str(runs["policy"]), "--episodes", "1",
                                      "--horizon", "30"])
    runpy.run_path(str(example), run_name="__main__")
    assert "strict success" in capsys.readouterr().out

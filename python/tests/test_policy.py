"""Policies from Python: a gymnasium loop reproduces ``disco eval`` bit for bit; bad input
raises a Python exception naming the value.

Bitwise means the same batching: ``disco eval --parallel-envs 1`` against one environment
stepped from Python, and ``--parallel-envs N`` against a vector environment of N. (A chunk
sampled in a batch of 2 differs from the same chunk sampled alone by up to ~3e-6: the CPU
kernels for one row and for several sum in different orders.)"""

from __future__ import annotations

import json

import numpy as np
import pytest

import disco

SEED, EPISODES, HORIZON = 5, 3, 40


def gym_rollouts(policy, early_stop, obs_type="state", task="drawer_open"):
    """EPISODES episodes of the cell seeded SEED, driven from Python one step at a time."""
    env = disco.PlaytableEnv(task=task, obs_type=obs_type, early_stop=early_stop, horizon=HORIZON)
    outcomes = []
    for e in range(EPISODES):
        obs, info = env.reset(seed=SEED) if e == 0 else env.reset()
        policy.reset(seed=SEED) if e == 0 else policy.reset()
        actions, done = [], False
        while not done:
            action = policy.select_action(obs)
            actions.append(action)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        outcomes.append((info, np.stack(actions)))
    return outcomes


def check_same_as_cell(cell, recorded, outcomes):
    assert len(cell["outcomes"]) == EPISODES
    for e, (o, (info, actions)) in enumerate(zip(cell["outcomes"], outcomes)):
        assert o["episode"] == info["episode"] == e
        assert o["success"] == info["is_success"]
        assert o["steps"] == info["steps"] == len(actions)
        assert o["stop"] == info["stop"]
        first = o["first_event"]["event"] if o["first_event"] else None
        assert first == info["first_event"]
        start, end = recorded.episodes[e]
        np.testing.assert_array_equal(recorded["action"][start:end], actions)


@pytest.mark.parametrize("early_stop", ["first-motion", "none"])
def test_a_gymnasium_rollout_is_disco_eval_bitwise(runs, tmp_path, early_stop):
    cells = disco.evaluate(runs["policy"], "drawer_open", tmp_path / "eval", seeds=[SEED],
                           episodes=EPISODES, horizon=HORIZON, parallel_envs=1,
                           early_stops=[early_stop], record=tmp_path / "rec", progress=False)
    [cell] = cells
    recorded = disco.Dataset(next((tmp_path / "rec").iterdir()))
    obs_type = "environment_state_agent_pos" if early_stop == "none" else "state"
    outcomes = gym_rollouts(disco.Policy.load(runs["policy"]), early_stop, obs_type)
    check_same_as_cell(cell, recorded, outcomes)
    # The cell is on disk: a second call reads it back instead of rerunning it.
    again = disco.evaluate(runs["policy"], "drawer_open", tmp_path / "eval", seeds=[SEED],
                           episodes=EPISODES, horizon=HORIZON, parallel_envs=1,
                           early_stops=[early_stop], record=tmp_path / "rec", progress=False)
    assert again[0]["wall_s"] == cell["wall_s"]


def test_a_dynaguide_rollout_is_disco_eval_bitwise(runs, tmp_path):
    guide = {"dynamics": runs["dyn"], "examples": runs["play"], "repeats": 2}
    [cell] = disco.evaluate(runs["policy"], "drawer_open", tmp_path / "eval", seeds=[SEED],
                            episodes=EPISODES, horizon=HORIZON, parallel_envs=1, guide=guide,
                            record=tmp_path / "rec", progress=False)
    assert cell["guidance"] is not None
    policy = disco.DynaGuide(disco.Policy.load(runs["policy"]), runs["dyn"], runs["play"],
                             task="drawer_open", repeats=2)
    assert policy.guided and policy.label.endswith("+dynaguide")
    recorded = disco.Dataset(next((tmp_path / "rec").iterdir()))
    check_same_as_cell(cell, recorded, gym_rollouts(policy, "first-motion"))


def test_a_vector_env_with_a_batched_policy_is_disco_eval_bitwise(runs, tmp_path):
    [cell] = disco.evaluate(runs["policy"], "drawer_open", tmp_path / "eval", seeds=[SEED],
                            episodes=EPISODES, horizon=HORIZON, parallel_envs=EPISODES,
                            early_stops=["none"], record=tmp_path / "rec", progress=False)
    recorded = disco.Dataset(next((tmp_path / "rec").iterdir()))
    env = disco.PlaytableVectorEnv(num_envs=EPISODES, early_stop="none", horizon=HORIZON)
    policy = disco.Policy.load(runs["policy"])
    obs, _ = env.reset(seed=SEED)
    policy.reset(seed=SEED)
    # Every episode runs in the batch until the first one ends (the engine then drops it).
    steps = min(o["steps"] for o in cell["outcomes"])
    for t in range(steps):
        actions = policy.select_action(obs)
        for e, (start, _) in enumerate(recorded.episodes):
            np.testing.assert_array_equal(recorded["action"][start + t], actions[e])
        obs, *_ = env.step(actions)


def test_batched_calls_and_chunks(runs):
    policy = disco.Policy.load(runs["policy"])
    env = disco.PlaytableVectorEnv(num_envs=4)
    obs, _ = env.reset(seed=1)
    policy.reset(seed=1)
    actions = policy.select_action(obs)
    assert actions.shape == (4, 7) and actions.dtype == np.float32
    chunk = policy.predict_action_chunk(obs)
    assert chunk.shape == (4, policy.n_action_steps, 7)
    # One row of the batch is the same episode run alone (to the kernels' summation order).
    alone = disco.Policy.load(runs["policy"])
    alone.reset(seed=1, episode=2)
    np.testing.assert_allclose(alone.select_action(obs[2]), actions[2], atol=1e-5)
    history = np.repeat(obs[:, None, :], policy.n_obs_steps, axis=1)
    assert policy.predict_action_chunk(history).shape == chunk.shape
    with pytest.raises(ValueError, match="call reset"):
        policy.select_action(obs[:3])


def test_bf16_weights_sample_what_f32_samples_to_their_rounding(runs):
    obs, _ = disco.PlaytableVectorEnv(num_envs=1).reset(seed=1)
    chunks = []
    for weights in ("f32", "bf16"):
        policy = disco.Policy.load(runs["policy"], weights=weights)
        policy.reset(seed=1)
        chunks.append(policy.predict_action_chunk(obs))
    f32, bf16 = chunks
    assert not np.array_equal(f32, bf16), "the kernels were not rounded"
    # One U-Net call stays within 1e-2 of f32 (the Rust tests); ten denoising steps compound
    # the rounding, still far below a wrong kernel's error (of the order of the actions).
    np.testing.assert_allclose(bf16, f32, atol=3e-2)


def test_bad_input_names_the_value(runs, tmp_path):
    policy = disco.Policy.load(runs["policy"])
    with pytest.raises(ValueError, match=r"shape \(31,\)"):
        policy.select_action(np.zeros(31, np.float32))
    bad = np.zeros(32, np.float32)
    bad[9] = np.inf
    with pytest.raises(ValueError, match="non-finite value at row 0, index 9"):
        policy.select_action(bad)
    with pytest.raises(ValueError, match="agent_pos"):
        policy.select_action({"pixels": np.zeros((8, 8, 3), np.uint8)})
    with pytest.raises(ValueError, match="fly_away"):
        disco.Policy.load(runs["policy"], task="fly_away")
    with pytest.raises(ValueError, match='weights="fp16"'):
        disco.Policy.load(runs["policy"], weights="fp16")
    with pytest.raises(disco.DiscoError, match=str(runs["play"])):
        disco.Policy.load(runs["play"])
    with pytest.raises(disco.DiscoError, match="nowhere"):
        disco.Policy.load(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="scale or target_rms"):
        disco.DynaGuide(runs["policy"], runs["dyn"], runs["play"], task="drawer_open", scale=1.5,
                        target_rms=0.1)
    with pytest.raises(ValueError, match="give task="):
        from disco import _disco
        _disco.PolicyCore(str(runs["policy"]), None, {"dynamics": str(runs["dyn"]),
                          "examples": str(runs["play"]), "scale": None, "target_rms": None,
                          "alpha": None, "repeats": None, "negatives": [],
                          "all_other_negatives": False, "max_examples": None}, None, "cpu")


def test_the_readme_example_runs(runs, capsys):
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    block = readme.split("```python\n", 1)[1].split("```", 1)[0]
    code = block.replace('"runs/pipeline/student/door_left/seed0"', repr(str(runs["policy"])))
    assert code != block, "the README's example loads a policy from another path"
    exec(compile(code, "README.md", "exec"), {})
    assert "success:" in capsys.readouterr().out

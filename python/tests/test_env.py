"""The gymnasium playtable: API conformance, seeding, the vector form, bad input."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import disco


@pytest.mark.parametrize("obs_type", ["state", "environment_state_agent_pos", "pixels_agent_pos"])
def test_check_env_passes(obs_type):
    env = gym.make("disco/Playtable-v0", task="drawer_open", obs_type=obs_type, observation_size=16,
                   render_size=32, horizon=20)
    check_env(env.unwrapped, skip_render_check=False)


def test_keys_and_shapes_follow_lerobot_sim_packages():
    env = disco.PlaytableEnv(obs_type="pixels_agent_pos", observation_size=24)
    obs, info = env.reset(seed=0)
    assert set(obs) == {"pixels", "agent_pos"}
    assert set(obs["pixels"]) == {"static", "gripper"}
    assert obs["pixels"]["static"].shape == (24, 24, 3) and obs["pixels"]["static"].dtype == np.uint8
    assert obs["agent_pos"].shape == (8,)
    assert info["is_success"] is False and info["episode"] == 0 and info["seed"] == 0
    state = disco.PlaytableEnv(obs_type="environment_state_agent_pos").reset(seed=0)[0]
    flat = disco.PlaytableEnv(obs_type="state").reset(seed=0)[0]
    np.testing.assert_array_equal(np.concatenate([state["agent_pos"], state["environment_state"]]), flat)
    assert env.render().shape == (256, 256, 3)


def test_reset_seeds_count_episodes_as_disco_eval_does():
    env = disco.PlaytableEnv()
    first, _ = env.reset(seed=7)
    second, info = env.reset()
    assert info["episode"] == 1 and not np.array_equal(first, second)
    again, _ = env.reset(seed=7, options={"episode": 1})
    np.testing.assert_array_equal(again, second)
    np.testing.assert_array_equal(env.reset(seed=7)[0], first)
    other, info = env.reset(seed=7, options={"task": "button_on"})
    assert env.task == "button_on" and info["task"] == "button_on"


def test_an_episode_ends_by_the_rules_it_was_given():
    env = disco.PlaytableEnv(horizon=5, early_stop="none")
    env.reset(seed=0)
    for t in range(5):
        _, reward, terminated, truncated, info = env.step(np.zeros(7, np.float32))
        assert reward == 0.0 and not terminated
    assert truncated and info["stop"] == "horizon" and info["steps"] == 5
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(7, np.float32))


def test_bad_input_raises_naming_the_value():
    with pytest.raises(ValueError, match="fly_away"):
        disco.PlaytableEnv(task="fly_away")
    with pytest.raises(ValueError, match="obs_type"):
        disco.PlaytableEnv(obs_type="voxels")
    with pytest.raises(ValueError, match="early-stop"):
        disco.PlaytableEnv(early_stop="sometimes")
    with pytest.raises(ValueError, match="unknown camera 'top'"):
        disco.PlaytableVectorEnv(num_envs=2, render_camera="top")
    env = disco.PlaytableEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="7"):
        env.step(np.zeros(6, np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.array([0, 0, np.nan, 0, 0, 0, 0], np.float32))
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"level": 3})


def test_the_vector_env_steps_the_same_episodes_as_single_envs():
    vec = gym.make_vec("disco/Playtable-v0", num_envs=3, vectorization_mode="vector_entry_point",
                       horizon=4, early_stop="none")
    assert isinstance(vec.unwrapped, disco.PlaytableVectorEnv)
    obs, info = vec.reset(seed=2)
    assert obs.shape == (3, 32) and list(info["episode"]) == [0, 1, 2]
    single = disco.PlaytableEnv(horizon=4, early_stop="none")
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(5, 3, 7)).astype(np.float32)
    trajectories = []
    for _ in range(5):
        trajectories.append(vec.step(actions[_]))
    for e in range(3):
        np.testing.assert_array_equal(single.reset(seed=2, options={"episode": e})[0], obs[e])
        for t in range(4):
            o, *_ = single.step(actions[t, e])
            np.testing.assert_array_equal(o, trajectories[t][0][e])
    # Step 4 truncated every episode; step 5 reset them as episodes 3, 4, 5 (NEXT_STEP).
    assert trajectories[3][3].all()
    last_obs, _, terminated, truncated, info = trajectories[4]
    assert list(info["episode"]) == [3, 4, 5] and not truncated.any() and not terminated.any()
    np.testing.assert_array_equal(single.reset(seed=2, options={"episode": 4})[0], last_obs[1])

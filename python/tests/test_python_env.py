"""The whole DiSCo loop from Python on an environment written in Python: a 2-D point mass
that must reach one of two goals (the Rust tests' point mass, re-implemented as a gymnasium
environment). Play data written from numpy → base policy → dynamics model → DynaGuide
teacher stepped in Python → student, and the student beats the base unguided."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

import disco

GOALS = np.array([[0.6, 0.0], [-0.6, 0.0]], dtype=np.float32)
NAMES = ["goal_0", "goal_1"]
SPEED, REACHED = 0.05, 0.1


class PointMass(gym.Env):
    """A point in the plane moved by velocity commands in [-1, 1] per axis; the task is to
    be within REACHED of goal ``goal``. Full episodes: only the horizon ends one."""

    metadata = {"render_modes": []}

    def __init__(self, goal: int = 0, horizon: int = 60):
        vec = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Dict({"agent_pos": vec, "environment_state": vec})
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.goal, self.horizon = goal, horizon

    def _obs(self):
        return {"agent_pos": self.pos.copy(), "environment_state": self.pos.copy()}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-0.1, 0.1, size=2).astype(np.float32)
        self.t = 0
        return self._obs(), {"is_success": False}

    def step(self, action):
        self.pos = self.pos + SPEED * np.clip(np.asarray(action, np.float32), -1, 1)
        self.t += 1
        success = bool(np.linalg.norm(self.pos - GOALS[self.goal]) < REACHED)
        return self._obs(), float(success), False, self.t >= self.horizon, {"is_success": success}


def play_episodes(count: int, rng: np.random.Generator) -> list[dict]:
    """Scripted reaches, episode e to goal e mod 2: proportional commands plus noise."""
    episodes = []
    for e in range(count):
        env = PointMass(goal=e % 2)
        obs, _ = env.reset(seed=int(rng.integers(1 << 31)))
        states, actions = [], []
        for _ in range(30):
            a = np.clip((GOALS[e % 2] - obs["agent_pos"]) / SPEED + 0.3 * rng.standard_normal(2), -1, 1)
            states.append(obs["agent_pos"])
            actions.append(a.astype(np.float32))
            obs, *_ = env.step(a)
        states = np.stack(states)
        episodes.append({
            "observation.state": states,
            "observation.environment_state": states,
            "action": np.stack(actions),
            "segments": [(NAMES[e % 2], 0)],
        })
    return episodes


def test_the_whole_loop_runs_from_python_and_the_student_beats_its_base(tmp_path):
    play = tmp_path / "play"
    data = disco.write_dataset(play, play_episodes(40, np.random.default_rng(7)), fps=10,
                               robot_type="point_mass", heldout=list(range(32, 40)), goal_examples=1)
    assert data.num_episodes == 40 and data.segment_labels == NAMES
    fast = {"batch_size": 32, "lr": 1e-3, "down_dims": [32, 64], "progress": False}
    disco.train_policy(play, tmp_path / "base", steps=500, **fast)
    disco.train_dynamics(play, tmp_path / "dyn", steps=300, batch_size=64, progress=False)

    # 20 point masses side by side: one batched policy call per step.
    env = gym.vector.SyncVectorEnv([lambda: PointMass(goal=0)] * 20)
    [base] = disco.evaluate(tmp_path / "base", "goal_0", tmp_path / "eval" / "base", env=env,
                            episodes=40, horizon=60, seeds=[11])
    guide = {"dynamics": tmp_path / "dyn", "examples": play}
    teacher = disco.collect(tmp_path / "base", "goal_0", tmp_path / "teacher", guide=guide, env=env,
                            episodes=40, horizon=60, seed=3, after_success=None)
    assert teacher["guided"] and teacher["kept"] == round(teacher["success_rate"] * 40)
    disco.distill(tmp_path / "teacher", tmp_path / "student", steps=500, **fast)
    [student] = disco.evaluate(tmp_path / "student", "goal_0", tmp_path / "eval" / "student",
                               env=env, episodes=40, horizon=60, seeds=[11])
    print(f"strict success on goal_0: base {base['strict_success']:.3f}, teacher "
          f"{teacher['success_rate']:.3f} ({teacher['kept']} kept), student {student['strict_success']:.3f}")
    assert teacher["success_rate"] > base["strict_success"] + 0.15
    assert student["strict_success"] > base["strict_success"] + 0.15
    # A finished cell is read back, not rerun.
    [again] = disco.evaluate(tmp_path / "student", "goal_0", tmp_path / "eval" / "student",
                             env=env, episodes=40, horizon=60, seeds=[11])
    assert again == student

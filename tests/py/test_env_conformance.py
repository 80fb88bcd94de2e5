"""pdt's MuJoCo environments against gymnasium 1.4.0's own (issue 4, SPEC.md §3).

gymnasium records seeded rollouts with random actions (until termination or 300 steps) for the
six locomotion ids; ``pdt env replay`` replays the same actions from the same qpos/qvel. Every
observation, reward, terminated and truncated flag must agree to 1e-9 (the test also reports
the largest difference; bit-exact is the expectation).
"""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

IDS = ["HalfCheetah-v4", "HalfCheetah-v5", "Hopper-v4", "Hopper-v5", "Walker2d-v4", "Walker2d-v5"]
EPISODES = 3
MAX_STEPS = 300
TOL = 1e-9


def record(env_id: str, seed: int) -> dict:
    env = gym.make(env_id)
    env.action_space.seed(seed)
    episodes = []
    for ep in range(EPISODES):
        obs0, _ = env.reset(seed=seed * 100 + ep)
        u = env.unwrapped
        rec = {
            "qpos": u.data.qpos.tolist(),
            "qvel": u.data.qvel.tolist(),
            "actions": [],
            "obs0": obs0.tolist(),
            "obs": [],
            "rewards": [],
            "terminated": [],
            "truncated": [],
        }
        for _ in range(MAX_STEPS):
            a = env.action_space.sample()
            obs, r, term, trunc, _ = env.step(a)
            rec["actions"].append([float(x) for x in a])
            rec["obs"].append(obs.tolist())
            rec["rewards"].append(float(r))
            rec["terminated"].append(bool(term))
            rec["truncated"].append(bool(trunc))
            if term or trunc:
                break
        episodes.append(rec)
    env.close()
    return {"env": env_id, "episodes": episodes}


@pytest.mark.parametrize("env_id", IDS)
def test_pdt_replays_gymnasium_rollouts(env_id, run, tmp_path):
    rec = record(env_id, seed=7)
    path = tmp_path / "rollouts.json"
    path.write_text(json.dumps(rec))
    p = run("env", "replay", str(path))
    assert p.returncode == 0, p.stderr
    got = json.loads(p.stdout)
    assert got["env"] == env_id
    worst = 0.0
    for want, have in zip(rec["episodes"], got["episodes"], strict=True):
        assert "error" not in have, have.get("error")
        assert len(have["obs"]) == len(want["obs"])
        worst = max(worst, float(np.max(np.abs(np.array(have["obs0"]) - want["obs0"]))))
        obs_diff = np.abs(np.array(have["obs"]) - np.array(want["obs"]))
        rew_diff = np.abs(np.array(have["rewards"]) - np.array(want["rewards"]))
        worst = max(worst, float(obs_diff.max()), float(rew_diff.max()))
        assert have["terminated"] == want["terminated"]
        assert have["truncated"] == want["truncated"]
    print(f"{env_id}: largest difference {worst:.3g}")
    assert worst <= TOL
    # Hopper and Walker2d fall within 300 random steps: termination is exercised, not just steps.
    if env_id.startswith(("Hopper", "Walker")):
        assert any(ep["terminated"][-1] for ep in rec["episodes"])


def test_truncation_at_1000_steps(run, tmp_path):
    """HalfCheetah never terminates: gymnasium's TimeLimit truncates step 1000, and so does pdt."""
    env = gym.make("HalfCheetah-v4")
    env.reset(seed=3)
    u = env.unwrapped
    qpos, qvel = u.data.qpos.tolist(), u.data.qvel.tolist()
    acts, truncs = [], []
    for _ in range(1000):
        a = np.zeros(6, dtype=np.float32)
        _, _, _, trunc, _ = env.step(a)
        acts.append(a.tolist())
        truncs.append(bool(trunc))
    path = tmp_path / "long.json"
    path.write_text(json.dumps({"env": "HalfCheetah-v4", "episodes": [{"qpos": qpos, "qvel": qvel, "actions": acts}]}))
    p = run("env", "replay", str(path))
    assert p.returncode == 0, p.stderr
    have = json.loads(p.stdout)["episodes"][0]
    assert have["truncated"] == truncs
    assert have["truncated"][-1] and not any(have["truncated"][:-1])


def test_bad_actions_and_unknown_envs_are_clear_errors(run, tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"env": "Hopper-v4", "episodes": [
        {"qpos": [0.0, 1.25, 0, 0, 0, 0], "qvel": [0.0] * 6, "actions": [[0.1, 0.2]]},
        {"qpos": [0.0, 1.25, 0, 0, 0, 0], "qvel": [0.0] * 6, "actions": [[0.1, float("nan"), 0.0]]},
    ]}).replace("NaN", "null"))
    # JSON has no NaN; null in a float array is refused by the parser: check the clear error.
    p = run("env", "replay", str(path))
    assert p.returncode != 0
    assert p.stderr.startswith("error: ") and "bad.json" in p.stderr and len(p.stderr.splitlines()) == 1
    path.write_text(json.dumps({"env": "Hopper-v4", "episodes": [
        {"qpos": [0.0, 1.25, 0, 0, 0, 0], "qvel": [0.0] * 6, "actions": [[0.1, 0.2]]},
    ]}))
    p = run("env", "replay", str(path))
    assert p.returncode == 0, p.stderr
    assert "action has 2 values, the env takes 3" in json.loads(p.stdout)["episodes"][0]["error"]
    path.write_text(json.dumps({"env": "Hopper-v4", "episodes": [
        {"qpos": [0.0, 1.25], "qvel": [0.0] * 6, "actions": []},
    ]}))
    p = run("env", "replay", str(path))
    assert p.returncode != 0 and "qpos has 2 values" in p.stderr, p.stderr
    path.write_text(json.dumps({"env": "Ant-v4", "episodes": []}))
    p = run("env", "replay", str(path))
    assert p.returncode != 0 and "unknown env 'Ant-v4'" in p.stderr, p.stderr

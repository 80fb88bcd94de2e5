"""FrankaKitchen-v1: pdt's env against gymnasium-robotics 1.4.2's own, under MuJoCo 3.17 with
the joint-type workaround (SPEC.md §11), through `pdt env replay`. The same seed and actions
give the same 59-dim observations bit for bit (its noise included, which the next step's
position targets read), the same rewards, terminations, truncations and task completions,
with the default keyword arguments and with every one changed."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from pdtlib import check_ok, run_pdt

gym = pytest.importorskip("gymnasium")
pytest.importorskip("gymnasium_robotics")


from kitchen_ref import reference  # noqa: E402


def replayed(pdt, tmp_path, options: dict, episodes: list[dict]):
    rec = tmp_path / "kitchen.json"
    rec.write_text(json.dumps({"env": "FrankaKitchen-v1", "options": options, "episodes": episodes}))
    return json.loads(check_ok(run_pdt(pdt, "env", "replay", rec)).stdout)["episodes"]


def assert_same(ref, got):
    assert got.get("error") is None, got["error"]
    obs = np.array([got["obs0"]] + got["obs"])
    assert obs.shape == (len(ref["obs"]), 59), obs.shape
    for t, (a, b) in enumerate(zip(ref["obs"], obs)):
        assert np.array_equal(a, b), f"step {t}: max |diff| {np.abs(a - b).max():.3g}"
    assert got["rewards"] == ref["rewards"]
    assert got["terminated"] == ref["terminated"] and got["truncated"] == ref["truncated"]
    for mine, theirs in zip(got["infos"], ref["infos"]):
        for key in ("tasks_to_complete", "step_task_completions", "episode_task_completions"):
            assert sorted(mine[key]) == sorted(theirs[key]), key


def actions(seed: int, n: int) -> np.ndarray:
    # float32, as pdt's policies give them; widened exactly for the reference.
    return np.random.default_rng(seed).uniform(-1.2, 1.2, (n, 9)).astype(np.float32)


def test_seeded_rollouts_equal_the_reference_bit_for_bit_up_to_the_time_limit(pdt, tmp_path):
    eps = [{"seed": s, "actions": actions(s, 280).tolist()} for s in (0, 7)]
    got = replayed(pdt, tmp_path, {}, eps)
    for ep, g in zip(eps, got):
        ref = reference({}, ep["seed"], np.array(ep["actions"], dtype=np.float32))
        assert len(ref["rewards"]) == 280 and ref["truncated"][-1]
        assert_same(ref, g)


def test_every_keyword_argument_changes_the_env_as_the_reference(pdt, tmp_path):
    options = {"tasks_to_complete": ["microwave", "kettle", "microwave"],
               "robot_noise_ratio": 0.05, "object_noise_ratio": 0.01,
               "remove_task_when_completed": False, "terminate_on_tasks_completed": False,
               "max_episode_steps": 40}
    eps = [{"seed": 11, "actions": actions(11, 40).tolist()}]
    assert_same(reference(options, 11, actions(11, 40)), replayed(pdt, tmp_path, options, eps)[0])


@pytest.mark.parametrize("remove,terminate", [(True, True), (False, False), (True, False)])
def test_completed_tasks_pay_and_end_the_episode_as_the_reference(pdt, tmp_path, remove, terminate):
    """From a state where the microwave is open and the light is on, with the robot held still:
    the reward counts the tasks within 0.3 of their goals; removed tasks pay once."""
    options = {"tasks_to_complete": ["microwave", "light switch", "slide cabinet"],
               "remove_task_when_completed": remove, "terminate_on_tasks_completed": terminate}
    env = gym.make("FrankaKitchen-v1")
    env.reset(seed=0)
    qpos = env.unwrapped.data.qpos.copy()
    env.close()
    qpos[22], qpos[17:19], qpos[19] = -0.75, [-0.69, -0.05], 0.37
    qvel = np.zeros(29)
    still = np.zeros((6, 9), dtype=np.float32)
    ref = reference(options, 2, still, state=(qpos, qvel))
    # Only the steps the episode had: pdt refuses a step after its end.
    used = still[:len(ref["rewards"])].tolist()
    got = replayed(pdt, tmp_path, options, [{"seed": 2, "qpos": qpos.tolist(),
                                             "qvel": qvel.tolist(), "actions": used}])[0]
    assert ref["rewards"][0] == 3.0, ref["rewards"]
    assert_same(ref, got)
    if terminate:
        assert got["terminated"] == [True] and len(got["obs"]) == 1


def test_bad_options_are_refused_in_one_line(pdt, tmp_path):
    from test_bad_input import assert_clean_error

    for options, said in [({"tasks_to_complete": ["dishes"]}, '"dishes"'),
                          ({"noise": 1}, "noise")]:
        rec = tmp_path / "bad.json"
        rec.write_text(json.dumps({"env": "FrankaKitchen-v1", "options": options,
                                   "episodes": [{"actions": []}]}))
        assert_clean_error(run_pdt(pdt, "env", "replay", rec), said)
    rec.write_text(json.dumps({"env": "Hopper-v4", "options": {}, "episodes": []}))
    assert_clean_error(run_pdt(pdt, "env", "replay", rec), "FrankaKitchen-v1's keyword arguments")


MAKE_MINARI = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
import kitchen_ref  # noqa: F401  (the joint-type workaround, and the env registered)
import gymnasium as gym, numpy as np, minari
from minari.data_collector import EpisodeBuffer
env = gym.make("FrankaKitchen-v1", max_episode_steps=12)
rng = np.random.default_rng(0)


def stack(dicts):
    if isinstance(dicts[0], dict):
        return {k: stack([d[k] for d in dicts]) for k in dicts[0]}
    return np.array(dicts)


bufs = []
for ep in range(2):
    o, _ = env.reset(seed=ep)
    obs, acts, rews, terms, truncs = [o], [], [], [], []
    for t in range(12):
        a = rng.uniform(-1, 1, 9)
        o, r, term, trunc, _ = env.step(a)
        obs.append(o); acts.append(a); rews.append(r); terms.append(term); truncs.append(trunc)
        if term or trunc:
            break
    bufs.append(EpisodeBuffer(id=ep, seed=ep, observations=stack(obs), actions=np.array(acts),
                              rewards=np.array(rews), terminations=np.array(terms),
                              truncations=np.array(truncs), infos={}))
minari.create_dataset_from_buffers(dataset_id="D4RL/kitchen/tiny-v0", buffer=bufs, env=env,
    algorithm_name="random", author="pdt", author_email="pdt@localhost",
    code_permalink="https://example.org", description="two random FrankaKitchen-v1 episodes")
d = minari.load_dataset("D4RL/kitchen/tiny-v0")
out = []
for e in d.iterate_episodes():
    out.append({"observation": e.observations["observation"].tolist(),
                "desired_goal": {k: v.tolist() for k, v in e.observations["desired_goal"].items()},
                "actions": e.actions.tolist()})
print(json.dumps(out))
"""


def test_a_minari_kitchen_dataset_converts_into_d4rls_layout(pdt, run, tmp_path, read_shards):
    """A dataset the real minari package records from the reference env (dict observations,
    T + 1 rows each) converts into D4RL's 60: robot qpos, object qpos, the goal at its
    indices; actions as recorded."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    pytest.importorskip("minari")
    here = Path(__file__).resolve().parent
    env = dict(os.environ, MINARI_DATASETS_PATH=str(tmp_path), PYTHONWARNINGS="ignore")
    proc = subprocess.run([sys.executable, "-c", MAKE_MINARI, str(here)], env=env, text=True,
                          capture_output=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    episodes = json.loads(proc.stdout.strip().splitlines()[-1])
    out = tmp_path / "out"
    check_ok(run("convert", tmp_path / "D4RL" / "kitchen" / "tiny-v0", "-o", out))
    s = read_shards(out)
    assert s.manifest["env"] == "kitchen" and s.manifest["kitchen_reward"] == "ordered"
    assert len(s.trajectories) == len(episodes) == 2
    goal_at = {"microwave": [22], "kettle": list(range(23, 30)), "light switch": [17, 18],
               "slide cabinet": [19], "hinge cabinet": [20, 21], "bottom burner": [11, 12],
               "top burner": [15, 16]}
    for t, e in zip(s.trajectories, episodes):
        o = np.array(e["observation"])
        goal = np.zeros((len(o), 30))
        for task, g in e["desired_goal"].items():
            goal[:, goal_at[task]] = np.array(g)
        want = np.concatenate([o[:, :9], o[:, 18:39], goal], axis=1).astype(np.float32)
        assert t["T"] == len(e["actions"]) == len(o) - 1
        np.testing.assert_array_equal(t["observations"], want[:-1])
        np.testing.assert_array_equal(t["next_observations"], want[1:])
        np.testing.assert_array_equal(t["actions"], np.array(e["actions"], dtype=np.float32))


TARGETS = ["microwave", "kettle", "light switch", "slide cabinet"]


def assert_kitchen_replays(path, samples: int = 100) -> None:
    """Sampled transitions of a kitchen D4RL file replay in gymnasium-robotics: the state, the
    last observed robot qpos (the observation's first 9, which the position target reads) and
    the action give the next transition's state."""
    with h5py.File(path) as f:
        obs, act = f["observations"][:], f["actions"][:]
        qpos, qvel = f["infos/qpos"][:], f["infos/qvel"][:]
        ends = f["terminals"][:] | f["timeouts"][:]
    env = gym.make("FrankaKitchen-v1", tasks_to_complete=TARGETS)
    env.reset(seed=0)
    robot = env.unwrapped.robot_env
    inside = np.flatnonzero(~ends)
    for i in np.random.default_rng(0).choice(inside, size=min(samples, len(inside)), replace=False):
        robot.set_state(qpos[i], qvel[i])
        robot._last_robot_qpos = obs[i, :9].astype(np.float64)
        robot.step(act[i].astype(np.float64))
        np.testing.assert_allclose(robot.data.qpos, qpos[i + 1], atol=1e-4)
    env.close()


def test_collected_kitchen_data_do_the_targets_in_order_and_replay_in_the_reference(
        run, tmp_path, read_shards):
    """`pdt collect kitchen --quality complete`: the scripted controller does the four target
    tasks in order within 280 steps; the file has D4RL's kitchen layout; every sampled
    transition's state, last observed robot qpos and action give the next state in
    gymnasium-robotics; each observation is its state with the env's noise and the targets'
    goal; and `pdt convert` relabels the very rewards recorded."""
    out = tmp_path / "kitchen-complete.hdf5"
    proc = run("collect", "kitchen", "--quality", "complete", "--episodes", "3", "-o", out,
               "--json")
    check_ok(proc)
    s = json.loads(proc.stdout)
    k = s["kitchen"]
    assert k["reward"] == "ordered" and k["target_planned"] == 3, k
    assert k["target_completed"] >= 2, k
    assert s["trajectories"] == 3 and s["return_max"] == 4.0, s
    with h5py.File(out) as f:
        assert f["metadata/algorithm"][()] == b"scripted DLS-IK controller (pdt)"
        assert f["metadata/kitchen_reward"][()] == b"ordered"
        obs, nxt, act = f["observations"][:], f["next_observations"][:], f["actions"][:]
        qpos, qvel, rew = f["infos/qpos"][:], f["infos/qvel"][:], f["rewards"][:]
        ends = f["terminals"][:] | f["timeouts"][:]
    assert obs.shape[1] == 60 and qpos.shape[1] == 30 and qvel.shape[1] == 29
    assert ends.sum() == 3 and ends[-1] and np.abs(act).max() <= 1.0
    assert len(obs) <= 3 * 280
    # The observation: the state plus the reference's noise bounds, then the targets' goal.
    np.testing.assert_allclose(obs[:, :9], qpos[:, :9], atol=1.1e-3)
    np.testing.assert_allclose(obs[:, 9:30], qpos[:, 9:30], atol=1e-4)
    goal = np.zeros(30)
    goal[22], goal[23:30], goal[17:19], goal[19] = -0.75, [-0.23, 0.75, 1.62, 0.99, 0, 0, -0.06], \
        [-0.69, -0.05], 0.37
    np.testing.assert_allclose(obs[:, 30:], np.broadcast_to(goal, (len(obs), 30)), atol=1e-6)
    np.testing.assert_array_equal(obs[1:][~ends[:-1]], nxt[:-1][~ends[:-1]])

    assert_kitchen_replays(out, samples=150)

    conv = tmp_path / "conv"
    check_ok(run("convert", out, "-o", conv))
    shards = read_shards(conv)
    assert shards.manifest["env"] == "kitchen" and shards.manifest["kitchen_reward"] == "ordered"
    np.testing.assert_array_equal(np.concatenate([t["rewards"] for t in shards.trajectories]), rew)


def test_partial_and_mixed_plans_and_the_other_labelling_rules(run, tmp_path, read_shards):
    """`mixed` never plans the targets in order and does the other tasks too; `partial` plans
    some episodes as the targets in order; `--kitchen-reward count` records Minari's per-step
    count, which `pdt convert --kitchen-reward count` computes again from the states."""
    # No "kitchen" in the name: convert reads the env from the file's metadata/env.
    out = tmp_path / "mixed.hdf5"
    proc = run("collect", "kitchen", "--quality", "mixed", "--episodes", "4", "--seed", "3",
               "--kitchen-reward", "count", "-o", out, "--json")
    check_ok(proc)
    k = json.loads(proc.stdout)["kitchen"]
    assert k["reward"] == "count" and k["target_planned"] == 0, k
    planned = {t: r["planned"] for t, r in k["tasks"].items()}
    assert sum(planned.values()) == 16 and sum(planned[t] for t in TARGETS) < 16, planned
    assert sum(r["completed"] for r in k["tasks"].values()) >= 10, k
    with h5py.File(out) as f:
        rew = f["rewards"][:]
        assert f["metadata/quality"][()] == b"mixed"
    conv = tmp_path / "conv"
    check_ok(run("convert", out, "-o", conv, "--kitchen-reward", "count"))
    s = read_shards(conv)
    np.testing.assert_array_equal(np.concatenate([t["rewards"] for t in s.trajectories]), rew)

    proc = run("collect", "kitchen", "--episodes", "6", "-o", tmp_path / "kitchen-partial.hdf5",
               "--json")
    check_ok(proc)
    s = json.loads(proc.stdout)
    assert s["quality"] == "partial" and s["kitchen"]["reward"] == "ordered", s
    assert 0 < s["kitchen"]["target_planned"] < 6, s


def test_a_kitchen_checkpoint_keeps_its_labelling_rule_and_eval_lists_the_tasks(run, tmp_path):
    """Training on kitchen data records the rule its rewards were labelled by; `pdt eval --json`
    says which tasks each episode did and how often each was done."""
    from pdtlib import REPO

    data = tmp_path / "count"
    src = tmp_path / "kitchen-mixed.hdf5"
    check_ok(run("collect", "kitchen", "--quality", "mixed", "--episodes", "3", "-o", src))
    check_ok(run("convert", src, "-o", data, "--kitchen-reward", "count"))
    cfg = REPO / "configs" / "demo.toml"
    for name, dataset in (("shipped", REPO / "datasets" / "kitchen-partial"), ("count", data)):
        ckpt = tmp_path / f"{name}.mpk"
        check_ok(run("train", "dt", "--data", dataset, "--trajectories", "2", "--steps", "5",
                     "--config", cfg, "--out", ckpt))
        info = json.loads(check_ok(run("checkpoint", ckpt, "--json")).stdout)
        assert info["dataset"]["kitchen_reward"] == ("count" if name == "count" else "ordered")
    ev = json.loads(check_ok(run("eval", "--checkpoint", tmp_path / "shipped.mpk", "--episodes",
                                 "2", "--max-steps", "30", "--json")).stdout)
    assert ev["env"] == "FrankaKitchen-v1" and len(ev["episodes"]) == 2, ev
    assert all(isinstance(e["tasks"], list) for e in ev["episodes"]), ev
    assert isinstance(ev["task_rates"], dict), ev

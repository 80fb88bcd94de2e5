"""FrankaKitchen-v1: pdt's env against gymnasium-robotics 1.4.2's own, under MuJoCo 3.17 with
the joint-type workaround (SPEC.md §11), through `pdt env replay`. The same seed and actions
give the same 59-dim observations bit for bit (its noise included, which the next step's
position targets read), the same rewards, terminations, truncations and task completions,
with the default keyword arguments and with every one changed."""

from __future__ import annotations

import json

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

import json

import numpy as np
import pytest

from tests.evaluate.lift import OBS_KEYS, lift_env_args
from zsbr.cli import main
from zsbr.errors import ZsbrError
from zsbr.evaluate.env import make_env, observation
from zsbr.evaluate.rollout import EvalJobConfig, evaluate
from zsbr.sim.episode import reseed

pytestmark = pytest.mark.sim  # rollouts in robosuite


def test_reseeding_fixes_the_initial_state_and_object_maps_to_object_state():
    env = make_env(lift_env_args())
    reseed(env, 7)
    first = env.reset()
    reseed(env, 8)
    other = env.reset()
    reseed(env, 7)
    again = env.reset()
    assert np.array_equal(first["cube_pos"], again["cube_pos"])
    assert not np.array_equal(first["cube_pos"], other["cube_pos"])
    obs = observation(first, OBS_KEYS)
    assert np.array_equal(obs["object"], first["object-state"].astype(np.float32))
    with pytest.raises(ZsbrError, match="no observation"):
        observation(first, ("robot0_made_up",))
    env.close()


def test_evaluation_rolls_a_trained_checkpoint_out_in_robosuite(lift_run):
    report = evaluate(EvalJobConfig(run=str(lift_run), trials=2, seed=3), progress=False)
    summary = report["summary"]
    assert summary["trials"] == 2 and summary["horizon"] == 6 and summary["env_name"] == "Lift"
    assert [t["steps"] for t in report["trials"]] == [6, 6]  # random policy: never lifts the cube in 6 steps
    assert summary["success_rate"] == 0 and summary["ci95_low"] == 0 and 0.6 < summary["ci95_high"] < 0.7
    saved = json.loads((lift_run / "eval" / f"{report['name']}.json").read_text())
    assert saved["trials"] == report["trials"] and saved["config"]["seed"] == 3
    # trials depend on their seed alone, not on which process ran them
    parallel = evaluate(EvalJobConfig(run=str(lift_run), trials=2, seed=3, workers=2), progress=False)
    assert [t["return"] for t in parallel["trials"]] == [t["return"] for t in report["trials"]]
    assert [t["seed"] for t in parallel["trials"]] == [t["seed"] for t in report["trials"]]


def test_evaluate_and_compare_commands(lift_run, capsys):
    assert main(["evaluate", str(lift_run), "--trials", "1", "--horizon", "3", "--video", "--video-trials", "1"]) == 0
    out = capsys.readouterr().out
    assert "success 0/1" in out and "horizon 3" in out
    assert (lift_run / "eval" / "seed0_trials1_h3_videos" / "trial_000.mp4").stat().st_size > 0
    assert main(["compare", str(lift_run)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split()[:2] == ["run", "selection"]
    assert "0.0% [0.0%," in table[2] and " all " in table[2] and "3/3" in table[2]
    assert main(["evaluate", str(lift_run), "--trials", "0"]) == 2
    assert main(["evaluate", str(lift_run), "--env-name", "NutAssemblySquare"]) == 2
    assert "0 env_meta values match (envs of its episodes: ['Lift'])" in capsys.readouterr().err


def test_compare_says_when_the_evaluation_is_of_an_earlier_checkpoint(lift_run, tmp_path, capsys):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(lift_run, run)
    evaluate(EvalJobConfig(run=str(run), trials=1, seed=0, horizon=2), progress=False)
    assert main(["compare", str(run)]) == 0
    assert " at step " not in capsys.readouterr().out
    assert main(["train", "--warehouse", str(lift_run.parent / "warehouse"), "--resume", str(run), "--steps", "6"]) == 0
    capsys.readouterr()
    assert main(["compare", str(run)]) == 0
    row = capsys.readouterr().out.splitlines()[2]
    assert " 6 " in row and "1 (h=2, seed 0) at step 4" in row


def test_the_policy_sees_the_current_state_not_robosuites_lagged_step_observation():
    from zsbr.evaluate.rollout import policy_observation

    env = make_env(lift_env_args())
    reseed(env, 0)
    env.reset()
    site = env.robots[0].eef_site_id["right"]
    rng = np.random.default_rng(0)
    for _ in range(5):
        raw, _, _, _ = env.step(rng.uniform(-1, 1, env.action_dim))
        obs = policy_observation(env, OBS_KEYS, {})
        env.sim.forward()
        now = env.sim.data.site_xpos[site]
        np.testing.assert_allclose(obs["robot0_eef_pos"], now, atol=1e-7)
        assert np.abs(raw["robot0_eef_pos"] - now).max() > 1e-6  # one physics substep behind
    env.close()

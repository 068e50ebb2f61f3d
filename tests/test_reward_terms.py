"""ldpd.reward_terms / ``ldpd.replay --reward-terms``: an episode's evaluation reward split into
paper eq. 2's weighted terms, recomputed from the recorded vehicles."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from ldpd.environment import make_env
from ldpd.evaluation import run_episodes
from ldpd.record import RunRecorder, list_episodes, load_episode
from ldpd.reward_terms import episode_terms, frame_terms, reward_settings, terms_table
from test_crashes import MERGE_ROAD, _frame
from test_record import CONFIG, _cli


def _step(k, x, lane, kind, crashed, speed, vehicle_id, alive):
    f = _frame(k, x, [0.0] * len(x), lane, kind, crashed, speed)
    f["agents"] = {"vehicle_id": np.asarray(vehicle_id, np.int64),
                   "alive": np.asarray(alive, bool), "reward": np.zeros(len(vehicle_id))}
    return f


# step 0: CAV 0 at 20 m/s 15 m behind HV 2 on the main road (speed 0.5, headway
# 4 log(15 / 24)); CAV 1 at 25 m/s at the merge lane's end, x 420 (speed 0.75, merge -4).
# step 1: CAV 1 crashed (the frame names no vehicle for it), CAV 0 alone at 20 m/s.
STEP0 = _step(0, [100.0, 420.0, 115.0], ["a-b-0", "b-c-1", "a-b-0"], [0, 0, 1],
              [False] * 3, [20.0, 25.0, 20.0], [0, 1], [True, True])
STEP1 = _step(1, [104.0, 421.0, 180.0], ["a-b-0", "b-c-1", "a-b-0"], [0, 0, 1],
              [False, True, False], [20.0, 25.0, 20.0], [0, -1], [True, True])
HEADWAY0 = 4.0 * math.log(15.0 / 24.0)  # -1.880


def test_the_terms_of_constructed_steps():
    cfg = reward_settings({})
    assert cfg["collision_weight"] == 200.0 and cfg["headway_default"] == 60.0
    t0 = frame_terms(STEP0, MERGE_ROAD, cfg)
    assert t0["speed"] == pytest.approx((0.5 + 0.75) / 2)
    assert t0["headway"] == pytest.approx(HEADWAY0 / 2)  # CAV 1 has no leader in its lane
    assert t0["merge"] == pytest.approx(-4.0 / 2) and t0["collision"] == 0.0
    assert t0["behind_hv"] == t0["headway"] and t0["behind_cav"] == 0.0  # CAV 0 follows HV 2
    assert t0["total"] == pytest.approx(0.625 + HEADWAY0 / 2 - 2.0)
    # the crash step: CAV 1 is still acting; its vehicle comes from the frame before
    ep = {"road": MERGE_ROAD, "frames": [STEP0, STEP1],
          "metrics": {"reward": t0["total"] + (0.5 + 0.75 - 200.0 - 4.0 * math.exp(-1e-3)) / 2,
                      "success": False, "avg_speed": 22.5}}
    got = episode_terms(ep)
    assert got["collision"] == pytest.approx(-100.0)  # -200 shared by the 2 acting CAVs
    assert got["speed"] == pytest.approx(1.25) and got["steps"] == 2
    assert got["merge"] == pytest.approx(-2.0 - 2.0 * math.exp(-1.0 / 1000.0))
    assert got["total"] == pytest.approx(got["recorded"], abs=1e-12)
    # a run's own weights (config env.overrides) are the ones used
    heavy = episode_terms({**ep, "config": {"env": {"overrides": {"collision_weight": 400.0}}}})
    assert heavy["collision"] == pytest.approx(-200.0)
    table = terms_table([("two steps", [got, heavy])])
    assert "check: the terms add up to the recorded reward in 1 of 2 episode(s)" in table


def test_the_terms_add_up_to_the_env_reward_on_real_episodes(tmp_path):
    """Batched env, scenario 1 easy, lineage's episode: every CAV holds FASTER, so some merge
    and crash; the terms recomputed from the recording equal the env's episode rewards."""
    env = make_env(1, "easy", num_envs=4, seed=0, backend="batched", remove_exited=False)

    def faster(td, _env):
        td.set(("agents", "action"), torch.full_like(td.get(("agents", "alive")), 3,
                                                     dtype=torch.int64))
        return td

    rec = RunRecorder(tmp_path)
    rec.start_run({**CONFIG, "env": {"remove_exited": False}}, env.spec_road.to_dict())
    metrics = run_episodes(env, faster, [1, 2, 3, 4], recorder=rec)
    rec.close()
    got = [episode_terms(load_episode(tmp_path, i.episode)) for i in list_episodes(tmp_path)]
    assert [g["recorded"] for g in got] == [m["reward"] for m in metrics]
    for g in got:
        assert g["total"] == pytest.approx(g["recorded"], abs=1e-9)
        parts = sum(g[k] for k in ("speed", "headway", "merge", "collision"))
        assert parts == pytest.approx(g["total"], abs=1e-9)
        assert g["behind_hv"] + g["behind_cav"] == pytest.approx(g["headway"], abs=1e-9)
        assert g["collision"] <= -200.0 / 4 or g["success"]  # at most 4 CAVs share a crash
    assert any(not g["success"] for g in got)


def test_replay_reward_terms_table_json_and_errors(tmp_path, capsys):
    with RunRecorder(tmp_path / "run") as rec:
        rec.start_run(CONFIG, MERGE_ROAD)
        rec.start_episode(0, {"seed": 0, "phase": "final", "scenario": 1, "density": "easy",
                              "n_cav": 2, "n_hv": 1})
        for fr in (STEP0, STEP1):
            rec.log_step(fr)
        rec.end_episode({"success": False, "collision": True, "avg_speed": 20.0, "pet": [],
                         "reward": -99.0, "n_cav": 2, "n_hv": 1, "steps": 2})
    code, out, err = _cli([str(tmp_path / "run"), "--reward-terms"], capsys)
    assert code == 0 and err == ""
    assert out.splitlines()[1].split() == ["episodes", "n", "reward", "speed", "headway",
                                           "merge", "collision", "behind", "HV", "behind",
                                           "CAV", "steps", "m/s"]
    assert out.splitlines()[2].split()[:3] == ["all", "1", "-99.00"]
    assert "in 0 of 1 episode(s)" in out  # -99 is not what the terms add up to
    code, out, _ = _cli([str(tmp_path / "run"), "--reward-terms", "--json"], capsys)
    [row] = json.loads(out)
    assert row["episode"] == 0 and row["collision"] == pytest.approx(-100.0)
    code, out, err = _cli([str(tmp_path / "run"), "--reward-terms", "--crashes"], capsys)
    assert code == 2 and "one at a time" in err


def test_an_episode_whose_cav_left_the_road_is_a_clear_error(tmp_path, capsys):
    gone = _step(1, [104.0, 180.0], ["a-b-0", "a-b-0"], [0, 1], [False] * 2, [20.0, 20.0],
                 [0, -1], [True, True])
    gone["vehicles"]["id"] = np.array([0, 2])
    with pytest.raises(ValueError, match="env.remove_exited=false"):
        episode_terms({"road": MERGE_ROAD, "frames": [STEP0, gone], "metrics": {}})

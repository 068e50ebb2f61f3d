"""ldpd.imitation: the students' actor fitted offline to a recorded teacher's actions; how much
of the teacher its observation can carry."""

from __future__ import annotations

import numpy as np
import pytest

from ldpd.imitation import ImitationError, fit, labelled_steps, main
from ldpd.record import RunRecorder
from test_record import CONFIG, ROAD


def _record(run, rule, episodes=10, steps=20, slots=3, teacher_block=False, seed=0, k=3):
    """Episodes whose actions follow ``rule(obs)`` (per agent); every action allowed. With
    ``teacher_block`` the actions taken are random and the rule's action is the frame's
    teacher advice (a run while taught), for agent slots 0 and 1 only (-1: no advice)."""
    rng = np.random.default_rng(seed)
    with RunRecorder(run) as rec:
        rec.start_run(CONFIG, ROAD)
        for e in range(episodes):
            rec.start_episode(e, {"seed": e, "phase": "eval", "scenario": 1, "density": "easy",
                                  "n_cav": slots, "n_hv": 0})
            for s in range(steps):
                obs = rng.standard_normal((slots, k, 7)).astype(np.float32)
                rule_action = np.array([rule(o) for o in obs], np.int64)
                frame = {"step": s, "t": 0.2 * s, "vehicles": {
                    "id": np.arange(slots), "kind": np.zeros(slots, np.int8),
                    "x": np.arange(slots) * 20.0, "y": np.zeros(slots), "heading": np.zeros(slots),
                    "speed": np.full(slots, 25.0), "length": np.full(slots, 5.0),
                    "width": np.full(slots, 2.0), "lane": ["a-b-0"] * slots,
                    "alive": np.ones(slots, bool), "crashed": np.zeros(slots, bool)},
                    "agents": {"vehicle_id": np.arange(slots), "observation": obs,
                               "action_mask": np.ones((slots, 5), bool),
                               "action": rng.integers(0, 5, slots) if teacher_block
                               else rule_action,
                               "reward": np.zeros(slots), "alive": np.ones(slots, bool)}}
                if teacher_block:
                    advice = rule_action.copy()
                    advice[2:] = -1
                    frame["teacher"] = {"action": advice, "corrected": np.zeros(slots, bool),
                                        "reasoning": [""] * slots}
                rec.log_step(frame)
            rec.end_episode({"success": True, "collision": False, "avg_speed": 25.0, "pet": [],
                             "reward": 1.0, "n_cav": slots, "n_hv": 0, "steps": steps})


def speed_up_if_clear(o):  # a function of the observation: speed up (3) or cruise (1)
    return 3 if o[1, 1] > 0 else 1


def test_a_teacher_that_is_a_function_of_the_observation_is_learnt(tmp_path):
    _record(tmp_path / "run", speed_up_if_clear)
    data = labelled_steps([tmp_path / "run"])
    assert data["obs"].shape == (10 * 20 * 3, 3, 7) and set(data["label"]) == {1, 3}
    r = fit(data, epochs=40)
    assert (r["episodes"], r["test_episodes"], r["steps"]) == (10, 2, 600)
    assert r["test"]["steps"] == 2 * 20 * 3
    assert r["majority"] == pytest.approx(max(np.bincount(data["label"])) / 600)
    assert r["test"]["accuracy"] >= 0.9 > r["majority"]
    assert r == fit(data, epochs=40)  # same seed, same numbers


def test_a_teacher_the_observation_does_not_carry_is_not(tmp_path):
    """Actions drawn at random (3 of 4 cruise): no network beats always cruising on unseen
    episodes by more than noise."""
    rng = np.random.default_rng(5)
    _record(tmp_path / "run", lambda o: int(rng.choice([1, 1, 1, 3])))
    r = fit(labelled_steps([tmp_path / "run"]), epochs=20)
    assert r["test"]["accuracy"] <= r["majority"] + 0.08
    assert r["test"]["recall"].keys() <= {"cruise", "speed up"}


def test_the_teacher_advice_of_a_taught_run_is_the_label(tmp_path):
    _record(tmp_path / "run", speed_up_if_clear, teacher_block=True)
    data = labelled_steps([tmp_path / "run"])
    assert len(data["label"]) == 10 * 20 * 2  # slot 2 had no advice
    assert fit(data, epochs=40)["test"]["accuracy"] >= 0.9


def test_errors_name_the_bad_input(tmp_path, capsys):
    assert main([str(tmp_path / "missing")]) == 2
    assert "no such file or directory" in capsys.readouterr().err
    _record(tmp_path / "one", speed_up_if_clear, episodes=1)
    with pytest.raises(ImitationError, match="1 episode"):
        fit(labelled_steps([tmp_path / "one"]))
    with pytest.raises(ImitationError, match="test_share=1.5"):
        fit(labelled_steps([tmp_path / "one"]), test_share=1.5)
    _record(tmp_path / "bad", lambda o: 7, episodes=2)
    with pytest.raises(ImitationError, match="outside 0..4"):
        labelled_steps([tmp_path / "bad"])
    _record(tmp_path / "other", speed_up_if_clear, episodes=2, k=5)  # another obs layout
    with pytest.raises(ImitationError, match=r"differ in shape \(\[\(3, 7\), \(5, 7\)\]\)"):
        labelled_steps([tmp_path / "one", tmp_path / "other"])
    assert main([str(tmp_path / "one"), str(tmp_path / "other")]) == 2
    assert "differ in shape" in capsys.readouterr().err


def test_the_command_prints_the_ceiling(tmp_path, capsys):
    _record(tmp_path / "run", speed_up_if_clear)
    assert main([str(tmp_path / "run"), "--epochs", "5"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("600 CAV-steps in 10 episodes (2 held out)")
    assert out[3].split()[:2] == ["train", "480"] and out[4].split()[:2] == ["test", "120"]

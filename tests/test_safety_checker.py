"""The Safety Checker: priority and margin numbers on constructed scenes, corrections verified by
stepping the real highway-env env."""

from __future__ import annotations

import copy
import dataclasses
import time

import numpy as np
import pytest
from scenes import make_env, place, run_env

from ldpd.envs.merge import MergeEnv
from ldpd.sim import FASTER, IDLE, LANE_LEFT, SLOWER, SimState, lane_table, predict
from ldpd.teacher.safety_checker import (
    PriorityConfig,
    SafetyChecker,
    corridors,
    priority,
    priority_terms,
    safety_margins,
)

T_N = 5


def _priority_scene(v1: float = 25.0):
    """Scenario 1: CAV0 on the merge lane at x 370 (20 m/s, no leader on its lane), CAV1 on the
    main lane at x 350 (``v1``) with an HV 30 m ahead."""
    env = make_env(1, 2, 1, seed=0)
    place(env, 0, "b-c-1", 370.0, 20.0)
    place(env, 1, "b-c-0", 350.0, v1)
    place(env, 2, "b-c-0", 380.0, 20.0)
    return env.scene()


def test_priority_hand_computed():
    scene = _priority_scene()
    # CAV0: p_m 0.5, p_e (370 - 320) / 100 = 0.5, p_h = -log(60 / (1.2 * 20)) = -log 2.5
    # CAV1: p_m 0, p_e 0, p_h = -log(30 / (1.2 * 25)) = 0
    p = priority(scene, noise=False)
    assert p[0] == pytest.approx(1.0 - np.log(2.5), abs=1e-12)  # 0.0837092681
    assert p[0] == pytest.approx(0.0837092681258, abs=1e-9)
    assert p[1] == pytest.approx(0.0, abs=1e-12)
    terms = priority_terms(scene)
    assert terms["p_m"].tolist() == [0.5, 0.0]
    assert terms["p_e"].tolist() == pytest.approx([0.5, 0.0])
    assert terms["headway"].tolist() == [60.0, 30.0]
    # the lineage weights (1, 1, 0.5)
    p_lin = priority(scene, PriorityConfig(weights=(1.0, 1.0, 0.5)), noise=False)
    assert p_lin[0] == pytest.approx(1.0 - 0.5 * np.log(2.5), abs=1e-12)
    # noise: N(0, 0.001) as a std, drawn from the passed generator, one draw per live slot
    pn = priority(scene, rng=np.random.default_rng(7))
    assert np.allclose(pn - p, np.random.default_rng(7).normal(0.0, 0.001, 2), atol=1e-15)
    assert priority(scene, rng=np.random.default_rng(7), noise=False).tolist() == p.tolist()
    # a stopped CAV: v floored at 0.1 m/s, a finite and low p_h = -log(30 / 0.12)
    p0 = priority(_priority_scene(v1=0.0), noise=False)
    assert p0[1] == pytest.approx(-np.log(250.0), abs=1e-12)
    # a slot without a live CAV
    dead = dataclasses.replace(scene, agent_vehicle=np.array([0, -1]))
    assert priority(dead, noise=False)[1] == -np.inf


def test_safety_margin_values():
    env = make_env(1, 1, 1, seed=0)
    # following at 20 m/s, 30 m centre to centre behind an HV at 20 m/s: steady state
    place(env, 0, "b-c-0", 350.0, 20.0)
    place(env, 1, "b-c-0", 380.0, 20.0, target_speed=20.0)
    st = SimState.from_scene(env.scene())
    lt = st.lanes
    corr = corridors(lt)
    assert [corr[lt.ids.index(i)] for i in ("a-b-0", "b-c-0", "c-d-0", "j-k-0", "k-b-0",
                                            "b-c-1")] == [0, 0, 0, 1, 1, 1]
    traj = predict(st, np.array([IDLE]), T_N)
    m = safety_margins(traj, 0, IDLE, corr, lt)
    assert m.shape == (T_N,)
    assert np.allclose(m, 25.0, atol=1e-9)  # 30 m - (5 + 5) / 2, bumper to bumper
    # lane change from the merge lane, HV 20 m ahead on the main lane: the min over the target
    # lane's (HV ahead) and the current lane's (the obstacle at 420) neighbours
    place(env, 0, "b-c-1", 360.0, 20.0)
    st = SimState.from_scene(env.scene())
    traj = predict(st, np.array([LANE_LEFT]), T_N)
    m = safety_margins(traj, 0, LANE_LEFT, corr, lt)
    x_e, x_hv = traj.x[1:, 0], traj.x[1:, 1]
    by_hand = np.minimum(np.abs(x_hv - x_e) - 5.0, (420.0 - x_e) - (5.0 + 2.0) / 2)
    assert np.allclose(m, by_hand, atol=1e-12)
    assert 15.0 < m[0] < 15.3  # 20 m - 5 m, a little more as the ego's x-speed drops while it turns
    # the same scene without the lane change: the obstacle ahead on the merge lane
    traj = predict(st, np.array([IDLE]), T_N)
    m = safety_margins(traj, 0, IDLE, corr, lt)
    assert np.allclose(m, (420.0 - traj.x[1:, 0]) - 3.5, atol=1e-12)


def _verify_with_env(env, proposed, corrected):
    """Step the real env from the same state: the proposed action crashes a CAV within T_n
    decisions, the corrected one does not."""
    orig = run_env(copy.deepcopy(env), proposed, T_N)
    fixed = run_env(copy.deepcopy(env), corrected, T_N)
    assert orig["cav_crash"], "the constructed action should crash in the real env"
    assert not fixed["cav_crash"] and fixed["steps"] == T_N
    assert not fixed["crashed"].any()


def test_merge_into_vehicle_alongside_is_corrected():
    env = make_env(1, 1, 1, seed=0)
    place(env, 0, "b-c-1", 360.0, 22.0)  # CAV on the merge lane
    place(env, 1, "b-c-0", 361.0, 22.0)  # HV alongside on the main lane
    scene = env.scene()
    assert scene.action_mask[0, LANE_LEFT]
    chk = SafetyChecker(n_step=T_N, seed=0)
    res = chk.check(scene, np.array([LANE_LEFT]))
    assert res.predicted_collision[0] and res.corrected[0]
    assert res.actions[0] != LANE_LEFT and scene.action_mask[0, res.actions[0]]
    assert not res.collision_after[0] and res.min_margin[0] > 0
    assert res.candidates[0][LANE_LEFT][0] is True  # the proposal's rollout crashes
    assert chk.stats["checks"] == 1 and chk.stats["corrections"] == 1
    assert chk.stats["predicted_collisions"] == 1
    _verify_with_env(env, np.array([LANE_LEFT]), res.actions)


def test_faster_into_slow_leader_is_corrected():
    env = make_env(1, 1, 1, seed=0)
    place(env, 0, "b-c-0", 330.0, 25.0)  # CAV at 25 m/s
    place(env, 1, "b-c-0", 350.0, 10.0, target_speed=10.0)  # a 10 m/s HV 20 m ahead
    scene = env.scene()
    chk = SafetyChecker(n_step=T_N, seed=0)
    res = chk.check(scene, np.array([FASTER]))
    assert res.predicted_collision[0] and res.corrected[0]
    assert res.actions[0] == SLOWER  # the only available action that keeps a margin
    assert not res.collision_after[0]
    _verify_with_env(env, np.array([FASTER]), res.actions)


def test_safe_actions_are_left_unchanged():
    env = make_env(2, 2, 1, seed=0)
    place(env, 0, "a-b-1", 150.0, 24.0)  # free lane a-b-0 to its left
    place(env, 1, "b-c-0", 330.0, 20.0)  # cruising, leader far ahead
    place(env, 2, "b-c-0", 400.0, 20.0)
    scene = env.scene()
    chk = SafetyChecker(n_step=T_N, seed=0)
    for actions in ([LANE_LEFT, IDLE], [IDLE, FASTER], [SLOWER, IDLE]):
        res = chk.check(scene, np.array(actions))
        assert res.actions.tolist() == actions
        assert not res.corrected.any() and not res.predicted_collision.any()
        assert (res.min_margin > 0).all()
    assert chk.stats["checks"] == 6 and chk.stats["corrections"] == 0
    assert chk.stats["rollouts"] == 3  # one rollout per check: nothing to correct
    fb = chk.safe_action(scene)
    assert fb.tolist() == [IDLE, IDLE] and chk.stats["calls"] == 3  # not counted


def test_priority_order_and_reuse():
    """Two CAVs: the merging one (higher priority) is checked first and corrected; the main-lane
    CAV alongside then keeps its safe action, checked against the corrected rollout."""
    env = make_env(1, 2, 1, seed=0)
    place(env, 0, "b-c-1", 380.0, 22.0)
    place(env, 1, "b-c-0", 381.0, 22.0)
    place(env, 2, "a-b-0", 200.0, 20.0)
    scene = env.scene()
    chk = SafetyChecker(n_step=T_N, seed=0)
    res = chk.check(scene, np.array([LANE_LEFT, IDLE]))
    assert res.order == [0, 1] and res.priority[0] > res.priority[1]
    assert res.corrected.tolist() == [True, False]
    assert res.actions[1] == IDLE and not res.collision_after.any()
    _verify_with_env(env, np.array([LANE_LEFT, IDLE]), res.actions)


def test_check_speed_8_cavs_8_hvs():
    env = MergeEnv(config={"scenario": 2, "density": "hard", "cav_range": [8, 8],
                           "hv_range": [8, 8]})
    env.reset(seed=3)
    rng = np.random.default_rng(3)
    chk = SafetyChecker(n_step=T_N, seed=0)
    times = []
    for _ in range(8):
        scene = env.scene()
        a = np.array([rng.choice(np.flatnonzero(m)) for m in scene.action_mask], dtype=np.int64)
        t0 = time.perf_counter()
        res = chk.check(scene, a)
        times.append(time.perf_counter() - t0)
        assert all(scene.action_mask[i, res.actions[i]] for i in res.order)
        _, _, term, trunc, _ = env.step(res.actions)
        if term or trunc:
            break
    print(f"check at 8 CAVs + 8 HVs: {1e3 * np.mean(times):.1f} ms mean, "
          f"{1e3 * np.max(times):.1f} ms max over {len(times)} checks")
    assert np.mean(times) < 1.0  # generous: a shared CPU; the measured figure is in the docs


def test_invalid_inputs():
    scene = _priority_scene()
    chk = SafetyChecker()
    with pytest.raises(ValueError):
        chk.check(scene, np.array([IDLE]))
    with pytest.raises(ValueError):
        chk.check(scene, np.array([IDLE, 7]))
    with pytest.raises(ValueError):
        SafetyChecker(n_step=0)
    assert lane_table(scene.road) is lane_table(scene.road)

"""ldpd.sim.physics against highway-env: fidelity on real episodes, and unit checks with numbers."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from scenes import make_env, place

from ldpd.envs.merge import MergeEnv
from ldpd.sim import (
    FASTER,
    IDLE,
    LANE_LEFT,
    SLOWER,
    SimState,
    apply_actions,
    idm_acceleration,
    mobil,
    neighbours,
    predict,
    step_decision,
    step_frame,
)
from ldpd.sim import physics as P

POS_TOL = 1e-3  # m
SPEED_TOL = 1e-3  # m/s


def random_actions(env, rng) -> np.ndarray:
    return np.array([rng.choice(np.flatnonzero(m)) for m in env.action_masks()], dtype=np.int64)


def compare(state: SimState, scene) -> dict:
    """Match the state's rows to the scene's vehicles by id; max errors and exact flags."""
    rows = {int(v): i for i, v in enumerate(state.vid)}
    idx = np.array([rows[int(v)] for v in scene.vid], dtype=np.int64)
    same_set = set(state.vid[state.present].tolist()) == set(scene.vid.tolist())
    out = {"same_set": same_set, "dpos": 0.0, "dv": 0.0, "crashed": True, "lane": True,
           "target_lane": True}
    if idx.size:
        out["dpos"] = float(max(np.abs(state.x[idx] - scene.x).max(),
                                np.abs(state.y[idx] - scene.y).max()))
        out["dv"] = float(np.abs(state.speed[idx] - scene.speed).max())
        out["crashed"] = bool((state.crashed[idx] == scene.crashed).all())
        out["lane"] = bool((state.lane[idx] == scene.lane).all())
        out["target_lane"] = bool((state.target_lane[idx] == scene.target_lane).all())
    out["ok"] = (same_set and out["dpos"] < POS_TOL and out["dv"] < SPEED_TOL and out["crashed"]
                 and out["lane"])
    return out


def test_constants_match_highway_env():
    from highway_env.road.lane import AbstractLane
    from highway_env.vehicle.controller import ControlledVehicle
    from highway_env.vehicle.kinematics import Vehicle
    from highway_env.vehicle.objects import Obstacle

    assert P.KP_A == ControlledVehicle.KP_A
    assert P.KP_HEADING == ControlledVehicle.KP_HEADING
    assert P.KP_LATERAL == ControlledVehicle.KP_LATERAL
    assert P.TAU_PURSUIT == ControlledVehicle.TAU_PURSUIT
    assert P.MAX_STEERING_ANGLE == ControlledVehicle.MAX_STEERING_ANGLE
    assert (P.MAX_SPEED, P.MIN_SPEED) == (Vehicle.MAX_SPEED, Vehicle.MIN_SPEED)
    assert P.LANE_VEHICLE_LENGTH == AbstractLane.VEHICLE_LENGTH
    assert P.OBSTACLE_SIZE == Obstacle.LENGTH == Obstacle.WIDTH


FIDELITY_CASES = [  # (scenario, density, terminate_on, seeds, the env's fast_road)
    (1, "easy", "cav_crash", (0, 1, 2), False),
    (1, "hard", "never", (3, 4), False),  # episodes go on after crashes: crashed cars, impacts
    (2, "easy", "cav_crash", (5, 6, 7), False),
    (2, "hard", "never", (8, 9), False),
    (2, "hard", "never", (10,), True),  # the env's default vectorised Road agrees as well
]


@pytest.mark.parametrize("scenario,density,terminate_on,seeds,fast_road", FIDELITY_CASES)
def test_fidelity_random_episodes(scenario, density, terminate_on, seeds, fast_road):
    """env.step vs step_decision from the same state with the same random valid actions;
    ``fast_road=False`` runs highway-env's own Road / RoadNetwork (the reference)."""
    env = MergeEnv(config={"scenario": scenario, "density": density,
                           "terminate_on": terminate_on, "fast_road": fast_road})
    steps = bad_env = 0
    bad_scene_without_impact = 0
    worst = (0.0, 0.0)
    for seed in seeds:
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        done = False
        while not done and steps < 50 * len(seeds):
            st = SimState.from_env(env)  # Scene + the pending collision impacts
            st_scene = SimState.from_scene(env.scene())
            a = random_actions(env, rng)
            nxt, nxt_scene = step_decision(st, a), step_decision(st_scene, a)
            _, _, term, trunc, _ = env.step(a)
            done = term or trunc
            new = env.scene()
            c = compare(nxt, new)
            steps += 1
            bad_env += not c["ok"]
            worst = (max(worst[0], c["dpos"]), max(worst[1], c["dv"]))
            # a Scene alone may only differ where highway-env had an impact pending
            if not compare(nxt_scene, new)["ok"] and not st.has_impact.any():
                bad_scene_without_impact += 1
    print(f"fidelity {scenario} {density}: {steps} decision steps")
    assert steps >= 40
    assert bad_env == 0, f"{bad_env}/{steps} decision steps differ (worst {worst})"
    assert bad_scene_without_impact == 0
    assert worst[0] < 1e-9 and worst[1] < 1e-9


def test_open_loop_prediction_matches_env():
    """predict() over 5 decisions (first action, then IDLE) against the real env, both roads."""
    for scenario, density, seed in ((1, "hard", 11), (2, "hard", 12), (2, "medium", 13)):
        env = MergeEnv(config={"scenario": scenario, "density": density, "fast_road": False})
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        for _ in range(6):  # from a few states along the episode
            for _ in range(3):
                _, _, term, trunc, _ = env.step(random_actions(env, rng))
                if term or trunc:
                    break
            if term or trunc:
                break
            a = random_actions(env, rng)
            traj = predict(SimState.from_env(env), a, 5)
            ref = copy.deepcopy(env)
            rows = {int(v): i for i, v in enumerate(traj.vid)}
            for k in range(5):
                _, _, t2, tr2, _ = ref.step(a if k == 0 else np.full_like(a, IDLE))
                s = ref.scene()
                idx = np.array([rows[int(v)] for v in s.vid], dtype=np.int64)
                assert np.abs(traj.x[k + 1, idx] - s.x).max(initial=0) < POS_TOL
                assert np.abs(traj.y[k + 1, idx] - s.y).max(initial=0) < POS_TOL
                assert np.abs(traj.speed[k + 1, idx] - s.speed).max(initial=0) < SPEED_TOL
                assert (traj.crashed[k + 1, idx] == s.crashed).all()
                assert (traj.lane[k + 1, idx] == s.lane).all()
                if t2 or tr2:
                    break


def test_batched_prediction_equals_single():
    """Rolling B action sets as one batched state gives each single rollout exactly (here with
    a collision in one of them: the CAV merging into the HV alongside)."""
    env = make_env(1, 2, 2, seed=0)
    place(env, 0, "b-c-1", 360.0, 22.0)
    place(env, 1, "b-c-0", 300.0, 24.0)
    place(env, 2, "b-c-0", 361.0, 22.0)
    place(env, 3, "b-c-0", 340.0, 21.0)
    st = SimState.from_env(env)
    joint = np.array([[a, b] for a in (LANE_LEFT, IDLE, FASTER, SLOWER) for b in (IDLE, FASTER)])
    batch = predict(st, joint, 5)
    assert batch.x.shape == (6, len(joint), st.n)
    for b, a in enumerate(joint):
        one = predict(st, a, 5)
        for name in ("x", "y", "speed", "heading", "lane", "target_lane", "crashed", "present"):
            assert np.array_equal(getattr(batch, name)[:, b], getattr(one, name)), (a, name)
    assert batch.crashed[-1, 0, 0] and not batch.crashed[-1, 2, 0]
    # the same through tile / step_decision / block
    tiled = step_decision(st.tile(3), joint[:3].reshape(-1))
    for b in range(3):
        one, blk = step_decision(st, joint[b]), tiled.block(b)
        for name in ("x", "y", "speed", "lane", "target_lane", "crashed", "agent_vehicle"):
            assert np.array_equal(getattr(blk, name), getattr(one, name)), (b, name)


def _two_hv_state(x_back=100.0, v_back=20.0, x_front=130.0, v_front=15.0, target=25.0):
    """Scenario 1: HV rows 1 (behind) and 2 (ahead) on a-b-0, the CAV parked on the ramp."""
    env = make_env(1, 1, 2, seed=0)
    place(env, 0, "j-k-0", 5.0, 10.0)
    place(env, 1, "a-b-0", x_back, v_back, target_speed=target)
    place(env, 2, "a-b-0", x_front, v_front, target_speed=target)
    return env, SimState.from_env(env)


def test_idm_two_vehicles_hand_formula():
    env, st = _two_hv_state()
    # a = a_max [1 - (v / v0)^delta - (d* / d)^2], v0 = min(target 25, lane limit 20) = 20,
    # d* = d0 + v T + v dv / (2 sqrt(a b)) with d0 10, T 1.5, a 3, b 5
    d_star = 10.0 + 20.0 * 1.5 + 20.0 * 5.0 / (2 * np.sqrt(3.0 * 5.0))
    expected = 3.0 * (1 - (20.0 / 20.0) ** 4) - 3.0 * (d_star / 30.0) ** 2
    assert np.isclose(d_star, 52.90994448735806)
    assert np.isclose(expected, -9.3315407522, atol=1e-8)
    got = idm_acceleration(st, 1, 2)[0]
    assert got == pytest.approx(expected, abs=1e-12)
    hv = env.road.vehicles[1]
    assert got == pytest.approx(hv.acceleration(hv, env.road.vehicles[2]), abs=1e-12)
    # free road: only the speed term, v0 clipped to the lane's 20 m/s
    free = idm_acceleration(st, 2, -1)[0]
    assert free == pytest.approx(3.0 * (1 - (15.0 / 20.0) ** 4), abs=1e-12)  # 2.05078125
    # the front vehicle found by the neighbour search, and the act: clip to ACC_MAX = 6
    front, rear = neighbours(st, 1, st.lane[1])
    assert (front[0], rear[0]) == (2, -1)
    nxt = step_frame(st)
    assert nxt.acceleration[1] == -6.0
    assert nxt.speed[1] == pytest.approx(20.0 - 6.0 / 15, abs=1e-12)
    assert nxt.acceleration[2] == pytest.approx(free, abs=1e-12)


def _mobil_env(case: str):
    """Scenario 2: an HV (row 1) on a-b-1 at x 100, 20 m/s, behind a 10 m/s HV (row 2) at x 115;
    on lane a-b-0 a third HV (row 3): far behind ("gap"), 4 m behind at 25 m/s ("no_gap"), or
    alongside the leader at x 115, 10 m/s ("no_gain": the same leader gap on both lanes)."""
    env = make_env(2, 1, 3, seed=0)
    place(env, 0, "j-k-0", 5.0, 10.0)
    place(env, 1, "a-b-1", 100.0, 20.0, target_speed=20.0, timer=0.5)
    place(env, 2, "a-b-1", 115.0, 10.0, target_speed=10.0, timer=0.5)
    x3, v3 = {"gap": (20.0, 10.0), "no_gap": (96.0, 25.0), "no_gain": (115.0, 10.0)}[case]
    place(env, 3, "a-b-0", x3, v3, target_speed=v3, timer=0.5)
    return env, SimState.from_env(env)


@pytest.mark.parametrize("case,accept", [("gap", True), ("no_gap", False), ("no_gain", False)])
def test_mobil_constructed_gaps(case, accept):
    env, st = _mobil_env(case)
    left = st.lanes.ids.index("a-b-0")
    hv = env.road.vehicles[1]
    assert bool(mobil(st, 1, left)[0]) is accept
    assert hv.mobil(("a", "b", 0)) is accept  # highway-env agrees
    own = idm_acceleration(st, 1, 2)[0]  # behind the slow leader: hard braking
    assert own < -6
    if case == "gap":  # free target lane: gain = 0 - own > 0.1, the new follower barely brakes
        assert idm_acceleration(st, 1, -1)[0] == pytest.approx(0.0, abs=1e-12)
        assert idm_acceleration(st, 3, 1)[0] > -1
    if case == "no_gap":  # the new follower, 4 m behind at 25 m/s, would brake beyond 9 m/s^2
        assert idm_acceleration(st, 3, 1)[0] < -9
    if case == "no_gain":  # the same leader gap on the target lane: no acceleration gain
        assert idm_acceleration(st, 1, 3)[0] == pytest.approx(own, abs=1e-12)
    # the timer fires MOBIL within a frame once it passes LANE_CHANGE_DELAY (1 s)
    st.timer[1] = 1.01
    env.road.vehicles[1].timer = 1.01
    nxt = step_frame(st)
    env.road.act()
    want = st.lanes.ids.index("-".join(map(str, env.road.vehicles[1].target_lane_index)))
    assert nxt.target_lane[1] == want == (left if accept else st.lane[1])
    assert nxt.timer[1] == pytest.approx(1.0 / 15)  # reset to 0 then stepped


def test_collisions_vehicles_and_obstacle():
    env = make_env(1, 1, 2, seed=0)
    place(env, 0, "b-c-1", 417.5, 15.0)  # about to hit the obstacle at x 420
    place(env, 1, "a-b-0", 100.0, 20.0)
    place(env, 2, "a-b-0", 103.0, 15.0)  # overlapping the HV behind
    st = SimState.from_env(env)
    nxt = step_frame(st)
    env.road.act()
    env.road.step(1 / 15)
    assert nxt.crashed.tolist() == [v.crashed for v in env.road.vehicles] == [True, True, True]
    pend = [v.impact for v in env.road.vehicles]
    assert all(p is not None for p in pend) and nxt.has_impact.all()
    assert np.allclose(nxt.impact, np.array(pend), atol=1e-12)
    nxt2 = step_frame(nxt)
    env.road.act()
    env.road.step(1 / 15)
    assert np.allclose(nxt2.x, [v.position[0] for v in env.road.vehicles], atol=1e-12)
    assert np.allclose(nxt2.speed, [v.speed for v in env.road.vehicles], atol=1e-12)


def test_meta_actions_and_exit():
    env = make_env(2, 2, 1, seed=0)
    place(env, 0, "a-b-1", 150.0, 24.0)
    place(env, 1, "c-d-0", 518.0, 25.0)
    place(env, 2, "a-b-0", 60.0, 20.0)
    st = SimState.from_scene(env.scene())
    a = np.array([LANE_LEFT, FASTER])
    st1 = apply_actions(st, a)
    assert st1.lanes.ids[st1.target_lane[0]] == "a-b-0"
    assert st1.target_speed[1] == 30.0 and st1.speed_index[1] == 4
    nxt = step_decision(st, a)
    env.step(a)
    c = compare(nxt, env.scene())
    assert c["ok"] and c["target_lane"]
    assert not nxt.present[1] and nxt.agent_vehicle[1] == -1  # left the road, as the env does
    with pytest.raises(ValueError):
        step_decision(st, np.array([0, 1, 2]))

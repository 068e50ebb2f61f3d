"""The ramp-merge environment: geometry, spawns, reward, metrics, masks, determinism, specs."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import ldpd  # noqa: F401  (registers ldpd/merge-v0)
from ldpd.envs import ConfigError
from ldpd.envs.config import DENSITIES, validate_config
from ldpd.envs.merge import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER, MergeEnv, reward_terms
from ldpd.envs.metrics import ON_CONFLICT_LANE, ON_MERGE_LANE, merge_pet
from ldpd.envs.road import road_spec


def make(**cfg) -> MergeEnv:
    return gym.make("ldpd/merge-v0", config=cfg).unwrapped


def random_valid(rng, mask):
    return np.array([rng.choice(np.flatnonzero(m)) for m in mask], dtype=np.int64)


# ---------------------------------------------------------------- geometry
def test_geometry_scenario_1():
    env = make(scenario=1)
    net = env.road.network
    expect = {  # lane id: (x0, x1, y at x0, y at x1)
        "a-b-0": (0, 320, 0, 0), "b-c-0": (320, 420, 0, 0), "c-d-0": (420, 520, 0, 0),
        "j-k-0": (0, 220, 10.5, 10.5), "k-b-0": (220, 320, 10.5, 4.0), "b-c-1": (320, 420, 4, 4),
    }
    assert set(env.spec_road.lane_ids) == set(expect)
    for lane_id, (x0, x1, y0, y1) in expect.items():
        a, b, i = lane_id.split("-")
        lane = net.get_lane((a, b, int(i)))
        assert lane.length == pytest.approx(x1 - x0)
        np.testing.assert_allclose(lane.position(0, 0), [x0, y0], atol=1e-9)
        np.testing.assert_allclose(lane.position(lane.length, 0), [x1, y1], atol=1e-9)
    assert env.spec_road.merge_end - env.spec_road.merge_start == 100.0
    assert net.get_lane(("b", "c", 1)).forbidden and not net.get_lane(("b", "c", 0)).forbidden
    # the sine lane: amplitude 3.25, pulsation 2 pi / 200, halfway it is at y = 7.25
    assert net.get_lane(("k", "b", 0)).position(50, 0)[1] == pytest.approx(7.25)
    assert env.road.objects[0].position.tolist() == [420.0, 4.0]


def test_geometry_scenario_2():
    spec = road_spec(validate_config({"scenario": 2}))
    ys = {l.id: l.y for l in spec.lanes if l.kind == "straight"}
    assert ys["a-b-0"] == 0 and ys["a-b-1"] == 4 and ys["b-c-2"] == 8 and ys["j-k-0"] == 14.5
    assert spec.merge_lane == "b-c-2" and spec.conflict_lane == "b-c-1"
    assert spec.lane("b-c-2").length == 100 and spec.length == 520
    assert len(spec.lanes) == 9


# ---------------------------------------------------------------- spawns
@pytest.mark.parametrize("scenario", [1, 2])
@pytest.mark.parametrize("density", DENSITIES)
def test_spawn_counts_cover_range_and_never_overlap(scenario, density):
    env = make(scenario=scenario, density=density)
    lo, hi = validate_config({"density": density})["density_ranges"][density][0]
    cav_seen, hv_seen = set(), set()
    for seed in range(200):
        env.reset(seed=seed)
        cav_seen.add(env.n_cav)
        hv_seen.add(env.n_hv)
        assert lo <= env.n_cav <= hi and lo <= env.n_hv <= hi
        assert len(env.road.vehicles) == env.n_cav + env.n_hv
        by_lane: dict = {}
        for v in env.road.vehicles:
            by_lane.setdefault(v.lane_index, []).append(v.position[0])
            assert 25.0 <= v.speed <= 27.0
        for xs in by_lane.values():
            xs = np.sort(xs)
            assert (np.diff(xs) > 5.0).all(), "two vehicles overlap on one lane"
    assert cav_seen == set(range(lo, hi + 1)) and hv_seen == set(range(lo, hi + 1))


@pytest.mark.parametrize("density,cavs,hvs", [("easy", {1, 2, 3}, {1, 2, 3}),
                                             ("medium", {2, 3, 4}, {2, 3, 4}),
                                             ("hard", {4, 5, 6}, {3, 4, 5})])
def test_lineage_traffic_draws_marl_cavs_counts(density, cavs, hvs):
    """traffic=lineage: MARL_CAVs' merge_env_v1 counts (hard: 4-6 CAVs but 3-5 HVs), the
    same episode counts in highway-env and the batched simulator for the same seeds."""
    from ldpd.sim.batched import BatchedMergeEnv

    import torch

    cfg = {"scenario": 1, "density": density, "traffic": "lineage"}
    env = make(**cfg)
    seeds = list(range(60))
    be = BatchedMergeEnv(cfg, num_envs=len(seeds), seed=0)
    be.reset(be.reset().empty().set("episode_seed", torch.tensor(seeds)))
    seen = set()
    for b, (n_cav, n_hv) in enumerate(zip(*be.counts())):
        env.reset(seed=seeds[b])
        assert (int(n_cav), int(n_hv)) == (env.n_cav, env.n_hv)
        seen.add((env.n_cav, env.n_hv))
    assert {c for c, _ in seen} == cavs and {h for _, h in seen} == hvs
    # cav_range set one by one still wins over the reading
    one = validate_config({**cfg, "cav_range": [1, 1]})
    assert one["density_ranges"][density][1] == [min(hvs), max(hvs)]


def test_traffic_names_its_readings():
    with pytest.raises(ConfigError, match="traffic='marl': allowed values are paper, lineage"):
        validate_config({"traffic": "marl"})
    own = {d: [[1, 1], [1, 1]] for d in DENSITIES}
    assert validate_config({"density_ranges": own})["density_ranges"] == own  # paper's: yours
    with pytest.raises(ConfigError, match="traffic='lineage' and density_ranges both"):
        validate_config({"traffic": "lineage", "density_ranges": own})


def test_a_runs_traffic_read_from_its_config():
    """What a run ran with (``run_env_value``): its env.traffic; before that key, counts
    given one by one that are a reading's for the run's density are that reading; others,
    or the same counts on another density, are the paper's with overrides."""
    from ldpd.envs.config import run_env_value

    assert run_env_value({"env": {"traffic": "lineage"}}, "traffic") == "lineage"
    assert run_env_value({"env": {}}, "traffic") == "paper"
    hard = {"cav_range": [4, 6], "hv_range": [3, 5]}
    assert run_env_value({"density": "hard", "env": {"overrides": hard}}, "traffic") == "lineage"
    assert run_env_value({"density": "easy", "env": {"overrides": hard}}, "traffic") == "paper"
    assert run_env_value({"density": "hard", "env": {"overrides": {"cav_range": [4, 6]}}},
                         "traffic") == "paper"


def test_cavs_split_between_main_road_and_ramp():
    env = make(scenario=1, density="medium", cav_range=[4, 4], hv_range=[0, 0])
    env.reset(seed=3)
    lanes = [v.lane_index[0] for v in env.cavs]
    assert lanes.count("j") == 2 and lanes.count("a") == 2


# ---------------------------------------------------------------- reward (paper eq. 2)
def test_reward_terms_hand_computed():
    r = reward_terms(crashed=False, speed=20.0, headway=12.0, on_merge_lane=True, x=400.0,
                     merge_end=420.0, merge_length=100.0)
    assert r["speed"] == pytest.approx(0.5)  # (20 - 10) / 20
    assert r["headway"] == pytest.approx(math.log(12 / 24))  # log(d / (1.2 v))
    assert r["merge"] == pytest.approx(-math.exp(-400 / 1000))  # -exp(-(x-420)^2 / (10 L))
    assert r["total"] == pytest.approx(0.5 + 4 * math.log(0.5) - 4 * math.exp(-0.4))
    crash = reward_terms(crashed=True, speed=35.0, headway=60.0, on_merge_lane=False, x=0.0,
                         merge_end=420.0, merge_length=100.0)
    assert crash["collision"] == -1 and crash["speed"] == 1.0 and crash["headway"] == 0.0
    assert crash["total"] == pytest.approx(-199.0)
    assert reward_terms(crashed=False, speed=0.0, headway=3.0, on_merge_lane=False, x=0,
                        merge_end=420, merge_length=100)["headway"] == 0.0


def test_env_reward_on_constructed_state():
    env = make(scenario=1, cav_range=[1, 1], hv_range=[1, 1], spawn_noise=0.0)
    env.reset(seed=0)
    cav, hv = env.road.vehicles
    lane0 = env.road.network.get_lane(("a", "b", 0))
    for v, x in ((cav, 100.0), (hv, 118.0)):
        v.position = lane0.position(x, 0)
        v.heading = 0.0
        v.lane_index, v.lane = ("a", "b", 0), lane0
    cav.speed, hv.speed = 20.0, 20.0
    rewards = env._agent_rewards(np.array([True]))
    assert rewards[0] == pytest.approx(0.5 + 4 * math.log(18 / 24))


# ---------------------------------------------------------------- episode end, metrics
def test_forced_collision_ends_episode():
    env = make(scenario=1, cav_range=[1, 1], hv_range=[1, 1], spawn_noise=0.0)
    env.reset(seed=0)
    cav, hv = env.road.vehicles
    lane0 = env.road.network.get_lane(("a", "b", 0))
    cav.position, hv.position = lane0.position(100.0, 0), lane0.position(107.0, 0)
    for v in (cav, hv):
        v.heading, v.lane_index, v.lane = 0.0, ("a", "b", 0), lane0
    cav.speed, hv.speed = 30.0, 5.0
    _, team, terminated, truncated, info = env.step(np.array([FASTER]))
    assert terminated and not truncated
    assert info["collision"] is True and info["success"] is False
    assert info["crashed"][0] and not info["alive"][0]
    assert info["agent_rewards"][0] < -190  # the -200 collision term dominates
    assert info["reward"] == pytest.approx(team)


def test_episode_runs_to_horizon_with_metrics():
    env = make(scenario=1, cav_range=[1, 1], hv_range=[0, 0])
    env.reset(seed=1)
    steps, done = 0, False
    while not done:
        _, _, term, trunc, info = env.step(np.array([IDLE]))
        steps += 1
        done = term or trunc
    # a lone CAV keeps its lane: no collision; it leaves or reaches the 100-step horizon
    assert info["success"] and not info["collision"]
    assert steps == info["steps"] and (steps == 100 or info["all_exited"])
    assert 20.0 < info["avg_speed"] < 27.5


@pytest.mark.parametrize("limit, slowest, fastest", [(20.0, 19.0, 20.05), (30.0, 23.0, 27.0)])
def test_hv_cruise_speed_is_capped_by_the_lane_speed_limit(limit, slowest, fastest):
    """highway-env 1.12.1's IDM clips an HV's target (its initial 25-27 m/s) to the lane's
    speed limit; the lineage's did not. A lone HV on the main road, 8 s (40 decisions) in:
    at the default 20 m/s it has slowed to the limit; at 30 it stays near its initial speed
    (above 23 m/s; a CAV ahead may hold it a little)."""
    env = make(scenario=1, cav_range=[1, 1], hv_range=[1, 1], speed_limit=limit)
    checked = 0
    for seed in range(6):
        env.reset(seed=seed)
        hv = [v for v in env.road.vehicles if v not in env.cavs][0]
        v0 = hv.speed
        for _ in range(40):
            env.step(np.array([IDLE]))
        if hv.crashed or hv not in env.road.vehicles or hv.lane_index[0] not in ("a", "b"):
            continue  # only an HV that cruised on the main road says what IDM aims at
        assert slowest <= hv.speed <= min(fastest, v0 + 0.05), (seed, v0, hv.speed)
        checked += 1
    assert checked >= 3


def test_vehicle_leaving_the_road():
    env = make(scenario=1, cav_range=[2, 2], hv_range=[0, 0])
    env.reset(seed=0)
    lane = env.road.network.get_lane(("c", "d", 0))
    v = env.cavs[0]
    v.position, v.heading, v.lane_index, v.lane = lane.position(99.0, 0), 0.0, lane.index if hasattr(lane, "index") else ("c", "d", 0), lane
    v.lane_index = v.target_lane_index = ("c", "d", 0)
    _, _, term, _, info = env.step(np.array([IDLE, IDLE]))
    assert info["exited"][0] and not info["alive"][0] and info["alive"][1]
    assert len(env.road.vehicles) == 1 and not term


def test_pet_hand_computed():
    # Merger m: x = 310 + 20 t, on the merge lane until t = 2.0 (x = 350), then the main lane.
    # Leader j: x = 300 + 30 t on the main lane. Follower k: x = 200 + 25 t.
    t = np.round(np.arange(0, 8.0001, 0.1), 10)
    x = np.stack([310 + 20 * t, 300 + 30 * t, 200 + 25 * t], axis=1)
    lane = np.full(x.shape, ON_CONFLICT_LANE)
    lane[t < 2.0 - 1e-9, 0] = ON_MERGE_LANE
    pets = merge_pet(t, x, lane, length=5.0, zone=(320, 420))
    # area [345, 355]: m occupies it from 2.0 until its centre reaches 355 (t = 2.25);
    # j leaves it at (355 - 300) / 30 = 1.8333 s; k enters at (345 - 200) / 25 = 5.8 s.
    assert sorted(pets) == pytest.approx([2.0 - 55 / 30, 5.8 - 2.25])


def test_pet_overlap_is_zero_and_outside_zone_ignored():
    t = np.round(np.arange(0, 6.0001, 0.1), 10)
    x = np.stack([310 + 20 * t, 330 + 20 * t], axis=1)
    lane = np.full(x.shape, ON_CONFLICT_LANE)
    lane[t < 2.0 - 1e-9, 0] = ON_MERGE_LANE
    # j is at 370 at t = 2.0, 20 m ahead of the area [345, 355]: it left at t = 1.25
    assert merge_pet(t, x, lane, 5.0, (320, 420)) == pytest.approx([0.75])
    # j alongside (x = 352 at t = 2.0): it occupies the area from 1.65 to 2.15 s, overlapping
    x2 = np.stack([310 + 20 * t, 312 + 20 * t], axis=1)
    assert merge_pet(t, x2, lane, 5.0, (320, 420)) == [0.0]
    assert merge_pet(t, x2, lane, 5.0, (400, 420)) == []  # merged at x = 350, outside


# ---------------------------------------------------------------- masks
def test_masks_lane_changes_and_speed_limits():
    env = make(scenario=1, cav_range=[2, 2], hv_range=[0, 0])
    env.reset(seed=0)
    m = env.action_masks()
    for i, v in enumerate(env.cavs):
        assert not m[i, LANE_RIGHT] and not m[i, LANE_LEFT]  # single lane / forbidden ramp
        assert m[i, IDLE]
    env.cavs[0].speed_index = 4
    env.cavs[1].speed_index = 0
    m = env.action_masks()
    assert not m[0, FASTER] and m[0, SLOWER] and m[1, FASTER] and not m[1, SLOWER]
    # padded slots (medium density has 6) are all-True so a masked categorical stays finite
    env2 = make(scenario=2, density="medium", cav_range=[4, 4])
    env2.reset(seed=0)
    assert env2.action_masks()[4:].all()


def test_mask_merge_lane_allows_change_left_only():
    env = make(scenario=2, cav_range=[1, 1], hv_range=[0, 0])
    env.reset(seed=0)
    v = env.cavs[0]
    lane = env.road.network.get_lane(("b", "c", 2))
    v.position, v.heading = lane.position(30.0, 0), 0.0
    v.lane_index = v.target_lane_index = ("b", "c", 2)
    v.lane = lane
    m = env.action_masks()[0]
    assert m[LANE_LEFT] and not m[LANE_RIGHT]
    lane1 = env.road.network.get_lane(("b", "c", 1))
    v.position, v.lane_index, v.lane = lane1.position(30.0, 0), ("b", "c", 1), lane1
    m = env.action_masks()[0]
    assert m[LANE_LEFT] and not m[LANE_RIGHT]  # merge lane is forbidden to enter


# ---------------------------------------------------------------- observation
def test_numpy_observation_equals_highway_env_kinematics():
    rng = np.random.default_rng(0)
    for scenario in (1, 2):
        a = make(scenario=scenario, density="hard", terminate_on="never")
        b = make(scenario=scenario, density="hard", terminate_on="never",
                 observation_backend="highway")
        oa, ia = a.reset(seed=5)
        ob, _ = b.reset(seed=5)
        for _ in range(15):
            np.testing.assert_allclose(oa, ob, atol=1e-6)
            act = random_valid(rng, ia["action_mask"])
            oa, _, _, _, ia = a.step(act)
            ob, *_ = b.step(act)
    assert oa.shape == (8, 5, 7)


def test_observation_rows():
    env = make(scenario=1, cav_range=[1, 1], hv_range=[1, 1], spawn_noise=0.0)
    obs, _ = env.reset(seed=0)
    cav, hv = env.road.vehicles
    ego = obs[0, 0]
    assert ego[0] == 1 and ego[1] == pytest.approx(cav.position[0] / 150, abs=1e-6)
    assert ego[3] == pytest.approx(cav.speed / 45, abs=1e-6)
    assert obs[0, 1, 1] == pytest.approx((hv.position[0] - cav.position[0]) / 150, abs=1e-6)
    assert (obs[0, 2:] == 0).all()


# ---------------------------------------------------------------- determinism, fast road
def rollout(env, seed, n=40):
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    out = [obs]
    for _ in range(n):
        obs, r, term, trunc, info = env.step(random_valid(rng, info["action_mask"]))
        out.append(obs)
        if term or trunc:
            break
    return np.stack(out), info


def test_same_seed_same_trajectory_bit_for_bit():
    a, ia = rollout(make(scenario=2, density="medium"), seed=11)
    b, ib = rollout(make(scenario=2, density="medium"), seed=11)
    assert a.tobytes() == b.tobytes()
    c, _ = rollout(make(scenario=2, density="medium"), seed=12)
    assert a.shape != c.shape or a.tobytes() != c.tobytes()


@pytest.mark.parametrize("scenario", [1, 2])
def test_vectorised_road_matches_highway_env_road(scenario):
    for seed in range(3):
        a, ia = rollout(make(scenario=scenario, density="hard", terminate_on="never"), seed, 60)
        b, ib = rollout(make(scenario=scenario, density="hard", terminate_on="never",
                             fast_road=False), seed, 60)
        np.testing.assert_allclose(a, b, atol=1e-9)
        np.testing.assert_allclose(ia["state"], ib["state"], atol=1e-9)
        assert (ia["crashed"] == ib["crashed"]).all() and (ia["alive"] == ib["alive"]).all()


# ---------------------------------------------------------------- config errors
@pytest.mark.parametrize("cfg, words", [
    ({"scenario": 3}, ["scenario=3", "1, 2"]),
    ({"density": "extreme"}, ["density='extreme'", "easy, medium, hard"]),
    ({"cav_range": [-1, 2]}, ["cav_range"]),
    ({"hv_range": [4, 2]}, ["hv_range"]),
    ({"lane_widht": 4}, ["lane_widht", "allowed keys", "lane_width"]),
    ({"hv_params": {"POLITENES": 1}}, ["POLITENES", "POLITENESS"]),
    ({"policy_frequency": 4}, ["simulation_frequency=15", "policy_frequency=4"]),
    ({"regional_reward": 3}, ["regional_reward=3", "true or false"]),
    ({"remove_exited": "no"}, ["remove_exited='no'", "true or false"]),
])
def test_bad_config_names_key_and_allowed(cfg, words):
    with pytest.raises(ConfigError) as e:
        gym.make("ldpd/merge-v0", config=cfg)
    for w in words:
        assert w in str(e.value)


def test_bad_action_is_a_clear_error():
    env = make(scenario=1, cav_range=[2, 2])
    env.reset(seed=0)
    with pytest.raises(ValueError, match="0..4"):
        env.step(np.array([7, 0]))
    with pytest.raises(ValueError, match="expected 2 integers"):
        env.step(np.array([0]))


# ---------------------------------------------------------------- rendering
def test_render_rgb_array_headless(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")  # the usual headless setting
    env = gym.make("ldpd/merge-v0", config={"scenario": 2}, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[1] == 1200
    assert frame.std() > 0  # not a blank image


# ---------------------------------------------------------------- regional reward (MARL_CAVs)
def test_regional_reward_neighbours_on_a_constructed_state():
    """MARL_CAVs' regionalR: the mean over a CAV and the CAVs just ahead of / behind it on its
    lane and its side lane (the ramp rules where a lane has no side lane); HVs and the merge
    lane's obstacle are neighbours that do not count. Both backends, the same numbers."""
    import torch
    from scenes import make_env as scene_env, place

    from ldpd.sim import SimState
    from ldpd.sim.batched import BatchedMergeEnv

    env = scene_env(scenario=1, n_cav=5, n_hv=1, regional_reward=True)
    for row, lane, x in ((0, "b-c-0", 350.0), (1, "b-c-1", 340.0), (2, "b-c-0", 380.0),
                         (3, "a-b-0", 200.0), (4, "k-b-0", 260.0), (5, "b-c-0", 330.0)):
        place(env, row, lane, x, 20.0)
    local = np.array([1.0, 2.0, 4.0, 8.0, 16.0])
    acting = np.ones(5, dtype=bool)
    # CAV 0: ahead CAV 2, behind the HV (not counted), the merge lane behind: CAV 1
    # CAV 1: the obstacle ahead on its lane; on the main lane CAV 0 ahead, the HV behind
    # CAV 2: CAV 0 behind; CAV 1 behind on the merge lane
    # CAV 3: on a-b-0 before the ramp's straight part ends (x 200 < 220): no side lane
    # CAV 4: on the ramp's converging lane it looks at a-b-0: CAV 3 behind
    expected = [7 / 3, 1.5, 7 / 3, 8.0, 12.0]
    assert env._regional_rewards(local, acting).tolist() == pytest.approx(expected)
    sized = {"scenario": 1, "cav_range": [5, 5], "hv_range": [1, 1], "regional_reward": True}
    be = BatchedMergeEnv(sized, num_envs=1, seed=0, pet=False)
    be.load_state(0, SimState.from_env(env), n_cav=5)
    got = be.regional(local[None], acting[None])
    assert got[0].tolist() == pytest.approx(expected)
    bt = BatchedMergeEnv(sized, num_envs=1, seed=0, pet=False,
                         array_backend="torch")
    bt.load_state(0, SimState.from_env(env), n_cav=5)
    got = bt.regional(torch.as_tensor(local[None]), torch.as_tensor(acting[None]))
    assert got[0].tolist() == pytest.approx(expected)
    # a CAV that is not acting (crashed or left before this step) is nobody's neighbour
    acting[2] = False
    assert env._regional_rewards(local * acting, acting).tolist() == pytest.approx(
        [1.5, 1.5, 0.0, 8.0, 12.0])


@pytest.mark.parametrize("scenario, density", [(1, "hard"), (2, "hard")])
def test_regional_reward_same_on_both_backends_over_episodes(scenario, density):
    from ldpd.fidelity import _valid
    from ldpd.sim import SimState
    from ldpd.sim.batched import BatchedMergeEnv

    cfg = {"scenario": scenario, "density": density, "regional_reward": True}
    env = MergeEnv(cfg)
    be = BatchedMergeEnv(cfg, num_envs=1, seed=0, pet=False)
    rng = np.random.default_rng(1)
    env.reset(seed=0)
    equal = differs = 0
    for step in range(60):
        a = _valid(rng, env.action_masks())
        be.load_state(0, SimState.from_env(env), n_cav=env.n_cav)
        res = be.step_arrays(a[None])
        _, _, term, trunc, info = env.step(a)
        equal += np.allclose(res["regional_rewards"][0], info["regional_rewards"], atol=1e-4)
        differs += not np.allclose(info["regional_rewards"], info["agent_rewards"])
        if term or trunc:
            env.reset(seed=step + 1)
    assert equal == 60 and differs > 30  # the same, and not the local reward under another name


@pytest.mark.parametrize("scenario", [1, 2])
def test_unavailable_actions_are_no_ops_on_both_backends(scenario):
    """algo.action_masking=false (the lineage's) lets a student pick an action the mask
    forbids (a lane that does not exist, FASTER at the top speed): highway-env then keeps the
    lane / speed, as IDLE would, and the batched backend does the same, step for step."""
    from ldpd.sim import SimState
    from ldpd.sim.batched import BatchedMergeEnv

    cfg = {"scenario": scenario, "density": "medium"}
    env = MergeEnv(cfg)
    be = BatchedMergeEnv(cfg, num_envs=1, seed=0, pet=False)
    rng = np.random.default_rng(3)
    env.reset(seed=0)
    unavailable = 0
    for step in range(60):
        mask = env.action_masks()
        a = rng.integers(0, 5, size=env.n_slots)
        unavailable += int((~mask[np.arange(env.n_slots), a] & env._alive).sum())
        be.load_state(0, SimState.from_env(env), n_cav=env.n_cav)
        be.step_arrays(a[None])
        _, _, term, trunc, _ = env.step(a)
        st, sc = be.st.block(0).numpy(), env.scene()
        rows = {int(v): i for i, v in enumerate(st.vid) if st.present[i]}
        assert set(rows) == set(sc.vid.tolist())
        idx = np.array([rows[int(v)] for v in sc.vid], dtype=np.int64)
        np.testing.assert_allclose(st.x[idx], sc.x, atol=1e-3)
        np.testing.assert_allclose(st.y[idx], sc.y, atol=1e-3)
        assert (st.lane[idx] == sc.lane).all()
        if term or trunc:
            env.reset(seed=step + 1)
    assert unavailable > 20
    # on a constructed state: LANE_LEFT from the leftmost lane and FASTER at the top speed
    from scenes import make_env as scene_env, place
    moved = []
    for action in (IDLE, LANE_LEFT, FASTER):
        e = scene_env(scenario=1, n_cav=1, n_hv=1)
        place(e, 0, "a-b-0", 100.0, 30.0)
        place(e, 1, "a-b-0", 5.0, 10.0)
        assert not e.action_masks()[0, LANE_LEFT] and not e.action_masks()[0, FASTER]
        e.step(np.array([action]))
        v = e.road.vehicles[0]
        moved.append((round(float(v.position[0]), 6), round(float(v.position[1]), 6),
                      v.lane_index, v.target_speed))
    assert moved[0] == moved[1] == moved[2]

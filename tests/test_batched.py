"""The batched backend (ldpd.sim.batched) against highway-env's MergeEnv: dynamics, observation,
mask, reward, state, episode metrics; TorchRL specs, Collector, seeding; the torch array path."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from ldpd.environment import make_env
from ldpd.envs.merge import MergeEnv
from ldpd.sim import SimState
from ldpd.sim import physics as P
from ldpd.sim.batched import BatchedMergeEnv, episode_seed
from ldpd.vocab import FASTER

POS_TOL, SPEED_TOL = 1e-3, 1e-3
CASES = [(s, d) for s in (1, 2) for d in ("easy", "medium", "hard")]


def _valid(rng, mask):
    return np.array([rng.choice(np.flatnonzero(m)) for m in mask], dtype=np.int64)


def _compare(st, scene):
    rows = {int(v): i for i, v in enumerate(st.vid) if st.present[i]}
    idx = np.array([rows[int(v)] for v in scene.vid], dtype=np.int64)
    same = set(st.vid[st.present].tolist()) == set(scene.vid.tolist())
    dpos = max(np.abs(st.x[idx] - scene.x).max(initial=0), np.abs(st.y[idx] - scene.y).max(initial=0))
    dv = np.abs(st.speed[idx] - scene.speed).max(initial=0)
    flags = (st.crashed[idx] == scene.crashed).all() and (st.lane[idx] == scene.lane).all()
    return same and dpos < POS_TOL and dv < SPEED_TOL and flags


@pytest.mark.parametrize("backend", ["numpy", "torch"])
@pytest.mark.parametrize("scenario,density", CASES)
def test_one_step_from_highway_states(scenario, density, backend):
    """States from MergeEnv episodes (SimState.from_env) loaded into the batched env, one
    decision by its stepping code vs env.step: positions, speeds, crash/lane flags, then the
    observation, mask, reward, state and done of the batched env vs MergeEnv's."""
    cfg = {"scenario": scenario, "density": density, "terminate_on": "never"}
    env = MergeEnv(cfg)
    be = BatchedMergeEnv(cfg, num_envs=2, seed=0, array_backend=backend, pet=False)
    rng = np.random.default_rng(scenario * 10 + len(density))
    env.reset(seed=scenario * 100 + len(density))
    n = 0
    for t in range(12):
        if t % 3 == 0:  # a few states along the episode
            a = _valid(rng, env.action_masks())
            be.load_state(1, SimState.from_env(env))
            acts = np.stack([np.full_like(a, P.IDLE), a])
            out = be.step_arrays(acts if backend == "numpy" else torch.as_tensor(acts))
            _, _, term, trunc, info = env.step(a)
            assert _compare(be.st.block(1).numpy(), env.scene())
            assert np.allclose(np.asarray(out["rewards"][1]), info["agent_rewards"], atol=1e-4)
            assert bool(out["terminated"][1]) == term
            assert np.allclose(np.asarray(be.observation()[1], dtype=np.float32),
                               env._observe(), atol=1e-6)
            assert (np.asarray(be.action_masks()[1]) == env.action_masks()).all()
            assert np.allclose(np.asarray(be.global_state()[1], dtype=np.float32),
                               env.global_state(), atol=1e-6)
            n += 1
        else:
            env.step(_valid(rng, env.action_masks()))
        if env.done:
            break
    assert n >= 1


@pytest.mark.parametrize("scenario,density", [(1, "easy"), (2, "hard")])
def test_same_seed_same_episode_as_merge_env(scenario, density):
    """A batched episode spawned from episode seed e is MergeEnv.reset(seed=e)'s episode, and
    stepping both with the same actions gives the same episode metrics."""
    cfg = {"scenario": scenario, "density": density}
    be = BatchedMergeEnv(cfg, num_envs=2, seed=3)
    seeds = be.last_seed.copy()
    assert (seeds == episode_seed(3, [0, 1], [0, 0])).all()
    envs = [MergeEnv(cfg) for _ in seeds]
    for e, s in zip(envs, seeds):
        e.reset(seed=int(s))
    for b, e in enumerate(envs):
        assert _compare(be.sim_state(b), e.scene())
    rng = np.random.default_rng(0)
    ended = {}
    for _ in range(100):
        acts = np.stack([_valid(rng, e.action_masks()) for e in envs])
        out = be.step_arrays(acts)
        for b, e in enumerate(envs):
            if e.done or b in ended:
                continue
            _, _, term, trunc, info = e.step(acts[b])
            assert bool(out["done"][b]) == (term or trunc)
            if term or trunc:
                ended[b] = True
                for k in ("reward", "avg_speed", "steps", "collision"):
                    assert float(out["episode"][k][b]) == pytest.approx(float(info[k]), abs=1e-6)
                a, m = float(out["episode"]["avg_pet"][b]), float(info["avg_pet"])
                assert (np.isnan(a) and np.isnan(m)) or a == pytest.approx(m, abs=1e-9)
        if len(ended) == len(envs):
            break
    assert len(ended) == len(envs)


def test_specs_collector_and_seeding():
    env = make_env(2, "hard", num_envs=4, seed=0, backend="batched")
    check_env_specs(env)
    td = env.rollout(30, break_when_any_done=False)
    assert td.batch_size == (4, 30)
    assert td["agents", "observation"].shape == (4, 30, 8, 5, 7)
    assert td["state"].shape == (4, 30, 16, 8)
    assert td["next", "agents", "reward"].shape == (4, 30, 8, 1)
    done = td["next", "done"].squeeze(-1)
    assert done.any()  # hard random drivers crash within 30 steps: partial resets happened
    assert (td["next", "episode", "steps"][done] >= 1).all()
    assert (td["next", "episode", "steps"][~done] == 0).all()
    idle = ~td["agents", "alive"]
    assert (td["next", "agents", "reward"][idle] == 0).all()
    assert td["next", "agents", "action_mask"][~td["next", "agents", "alive"]].all()
    # same seed, same rollout
    torch.manual_seed(0)
    a = make_env(1, "medium", num_envs=3, seed=7, backend="batched").rollout(
        40, break_when_any_done=False)
    torch.manual_seed(0)
    b = make_env(1, "medium", num_envs=3, seed=7, backend="batched").rollout(
        40, break_when_any_done=False)
    assert torch.equal(a["next", "agents", "observation"], b["next", "agents", "observation"])
    assert not torch.equal(a[0]["agents", "observation"], a[1]["agents", "observation"])
    # a Collector over it
    from torchrl.collectors import Collector

    env = make_env(1, "easy", num_envs=8, seed=1, backend="batched")
    col = Collector(env, None, frames_per_batch=8 * 20, total_frames=8 * 60)
    n = 0
    for batch in col:
        assert batch.numel() == 160
        n += int(batch["next", "done"].sum())
    col.shutdown()
    assert n >= 1
    # scene(b) feeds the Safety Checker
    from ldpd.teacher.safety_checker import SafetyChecker

    sc = env.scene(3)
    res = SafetyChecker(n_step=3, seed=0).check(sc, np.full(env.n_agents, P.IDLE))
    assert res.actions.shape == (env.n_agents,)


def test_load_state_keeps_slots_when_an_earlier_cav_is_gone():
    """A highway state whose first CAV crashed or left while later ones drive on, loaded into
    the batched env after an unrelated state: each vehicle lands on its own slot (row = spawn
    index), so one decision gives MergeEnv's observation, mask, reward and alive flags."""
    cfg = {"scenario": 2, "density": "medium", "terminate_on": "never"}
    be = BatchedMergeEnv(cfg, num_envs=1, seed=0, pet=False)
    rng = np.random.default_rng(5)
    found = 0
    for seed in range(40):
        env = MergeEnv(cfg)
        env.reset(seed=seed)
        for _ in range(100):
            alive = env._alive.copy()
            if not alive[0] and alive[1:].any():
                break
            _, _, term, trunc, _ = env.step(_valid(rng, env.action_masks()))
            if term or trunc:
                break
        else:
            continue
        if alive[0] or not alive[1:].any():
            continue
        found += 1
        be.load_state(0, SimState.from_env(env), n_cav=env.n_cav)
        assert (be.alive[0] == env._alive).all()
        a = _valid(rng, env.action_masks())
        out = be.step_arrays(a[None])
        _, _, term, _, info = env.step(a)
        assert np.allclose(out["rewards"][0], info["agent_rewards"], atol=1e-4)
        assert (be.alive[0] == env._alive).all()
        assert np.allclose(be.observation()[0].astype(np.float32), env._observe(), atol=1e-6)
        assert (be.action_masks()[0] == env.action_masks()).all()
        assert np.allclose(be.global_state()[0].astype(np.float32), env.global_state(), atol=1e-6)
        if found == 3:
            break
    assert found == 3


def test_device_check_runs_and_agrees_on_the_cpu(tmp_path):
    """The prepared GPU script (make device-check), run with --device cpu at small sizes:
    torch arrays agree with numpy and the JSON carries a ratio for every size."""
    import json

    from ldpd.bench import devicecheck

    out = tmp_path / "dc.json"
    devicecheck.main(["--device", "cpu", "--sizes", "16", "--steps", "3", "--train-envs", "2",
                      "--train-episodes", "2", "--population-k", "1,2",
                      "--population-episodes", "4", "--out", str(out)])
    res = json.loads(out.read_text())
    [train] = res["training"]  # device=cpu: the CPU row only
    assert train["device"] == "cpu" and train["episodes"] >= 2 and train["frames_per_s"] > 0
    assert res["equality"]["equal"] and res["equality"]["max_dx"] < 1e-9
    assert [r["path"] for r in res["speed"]][-1] == "batched B=16, torch on cpu"
    assert [(r["device"], r["k"]) for r in res["population"]] == [("cpu", 1), ("cpu", 2)]
    assert all(r["decisions_per_s"] > 0 and r["x_highway"] > 0 for r in res["speed"])
    with pytest.raises(SystemExit, match="--sizes='x'"):
        devicecheck.main(["--device", "cpu", "--sizes", "x"])


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_partial_reset_outputs_equal_a_full_recomputation(backend):
    """A partial reset recomputes the reset envs' observation, mask and state only (the others
    come from the last step): after every reset they equal the whole batch computed afresh."""
    cfg = {"scenario": 1, "density": "hard"}  # default termination: resets most steps
    env = BatchedMergeEnv(cfg, num_envs=12, seed=4, array_backend=backend)
    rng = np.random.default_rng(1)
    td = env.reset()
    partial = 0
    for _ in range(40):
        m = td["agents", "action_mask"].numpy()
        td["agents", "action"] = torch.from_numpy(_valid(rng, m.reshape(-1, 5)).reshape(12, -1))
        out, td = env.step_and_maybe_reset(td)
        n_done = int(out["next", "done"].sum())
        partial += 0 < n_done < 12
        full = [a.cpu().numpy() if torch.is_tensor(a) else np.asarray(a)
                for a in (env.observation(), env.action_masks(), env.global_state())]
        assert np.array_equal(td["agents", "observation"].numpy(), full[0].astype(np.float32))
        assert np.array_equal(td["agents", "action_mask"].numpy(), full[1])
        assert np.array_equal(td["state"].numpy(), full[2].astype(np.float32))
    assert partial >= 5


def _same_metrics(a: dict, b: dict, speed_tol: float = 0.0) -> bool:
    """Two end-of-episode dicts: the same keys, types and values (NaN equal to NaN); avg_speed
    within speed_tol (the backends sum the CAV speeds in different orders)."""
    if a.keys() != b.keys() or any(type(a[k]) is not type(b[k]) for k in a):
        return False
    for k in a:
        x, y = a[k], b[k]
        if k == "avg_speed":
            if not (abs(x - y) <= speed_tol or (np.isnan(x) and np.isnan(y))):
                return False
        elif isinstance(x, float):
            if not (x == y or (np.isnan(x) and np.isnan(y))):
                return False
        elif x != y:
            return False
    return True


@pytest.mark.parametrize("scenario,density", [(1, "medium"), (2, "hard")])
def test_per_env_interface_matches_merge_env(scenario, density):
    """scenes / counts / episode_end / num_envs / scenario / density / spec_road of the batched
    env for given episode seeds: the scenes and counts of MergeEnv.reset(seed), and on each
    env's done step the dict MergeEnv puts in info["episode"] (same names, types and values)."""
    cfg = {"scenario": scenario, "density": density}
    seeds = [4, 15, 23]
    be = BatchedMergeEnv(cfg, num_envs=3, seed=0)
    be.reset(be.reset().empty().set("episode_seed", torch.tensor(seeds)))
    hw = [MergeEnv(cfg) for _ in seeds]
    infos = [h.reset(seed=s)[1] for h, s in zip(hw, seeds)]
    assert be.num_envs == 3 and (be.scenario, be.density) == (scenario, density)
    assert be.spec_road == hw[0].spec_road
    assert [s.vid.tolist() for s in be.scenes()] == [h.scene().vid.tolist() for h in hw]
    assert [s.step for s in be.scenes([2, 0])] == [0, 0] and be.scenes([]) == []
    n_cav, n_hv = be.counts([2, 0])
    assert n_cav.tolist() == [hw[2].n_cav, hw[0].n_cav] and n_hv.tolist() == [hw[2].n_hv, hw[0].n_hv]
    with pytest.raises(IndexError, match="out of range 0..2"):
        be.counts([3])
    rng = np.random.default_rng(0)
    ends = {}
    for _ in range(100):
        acts = np.stack([_valid(rng, i["action_mask"]) for i in infos])
        td = be.step(TensorDict({("agents", "action"): torch.as_tensor(acts)}, [3]))
        for b, h in enumerate(hw):
            if b in ends:
                continue
            _, _, term, trunc, infos[b] = h.step(acts[b])
            if term or trunc:
                ends[b] = True
                ep = infos[b]["episode"]
                assert _same_metrics(be.episode_end(b), ep, speed_tol=1e-9)
                # from the done step's ("episode", k) entries (float32), env b's own for the rest
                m = be.episode_end(b, td["next", "episode"])
                assert m["reward"] == pytest.approx(ep["reward"], rel=1e-6)
                assert (m["collision"], m["n_cav"], m["steps"], m["pet"]) == (
                    ep["collision"], ep["n_cav"], ep["steps"], ep["pet"])
        if len(ends) == 3:
            break
    assert len(ends) == 3


def test_shared_definitions_on_both_backends():
    """One definition each, used by both backends: the specs (merge_specs for the batch shape),
    the slot allocation (the same draws), the reward (eq. 2 on arrays, the scalar form too)."""
    from ldpd.envs.reward import agent_rewards, reward_terms
    from ldpd.envs.road import road_spec
    from ldpd.envs.spawn import allocate_slots, draw_episode
    from ldpd.envs.torchrl_env import MergeTorchEnv, merge_specs

    cfg = {"scenario": 2, "density": "hard"}
    be, te = BatchedMergeEnv(cfg, num_envs=5, seed=0), MergeTorchEnv(cfg)
    for env in (be, te):
        specs = merge_specs(env.batch_size, env.n_agents, env.k_obs, env.n_state)
        for name, spec in specs.items():
            assert getattr(env, name) == spec
    full = te.env.cfg
    a = allocate_slots(np.random.default_rng(7), full, 6, 7)
    assert a == allocate_slots(np.random.default_rng(7), full, 6, 7, road_spec(full))
    assert sorted(k for k, _, _ in a) == [0] * 6 + [1] * 7
    ep = draw_episode(np.random.default_rng(11), full)
    te.env.reset(seed=11)
    assert (te.env.n_cav, te.env.n_hv) == (ep["n_cav"], ep["n_hv"])
    assert np.array_equal(te.env.scene().speed, ep["speed"])
    spec = road_spec(full)
    r = agent_rewards(np, full, spec, ego_x=np.array([400.0, 100.0]), ego_lane=np.array([8, 0]),
                      ego_speed=np.array([20.0, 20.0]), ego_crashed=np.array([False, True]),
                      merge_lane=spec.lane_ids.index(spec.merge_lane),
                      x=np.array([400.0, 100.0, 412.0]), lane=np.array([8, 0, 8]),
                      present=np.array([True, True, True]), acting=np.array([True, False]))
    assert spec.lane_ids[8] == spec.merge_lane
    assert r[1] == 0.0 and r[0] == reward_terms(
        crashed=False, speed=20.0, headway=12.0, on_merge_lane=True, x=400.0,
        merge_end=spec.merge_end, merge_length=spec.merge_end - spec.merge_start)["total"]


@pytest.mark.parametrize("remove_exited", [True, False])
def test_the_road_end_on_both_backends(remove_exited):
    """A lone CAV speeding up (FASTER) reaches the road's end (x 520) before the horizon. Vehicles
    that leave (remove_exited=True): both backends end the episode when it leaves. The lineage's
    episode (False): it drives on to step 100, and each step past the end earns exactly the
    speed term, 1.0 at 30 m/s (no leader, no merge lane); both backends give the same metrics."""
    cfg = {"scenario": 1, "cav_range": [1, 1], "hv_range": [0, 0],
           "remove_exited": remove_exited}
    be = BatchedMergeEnv(cfg, num_envs=1, seed=5)
    env = MergeEnv(cfg)
    env.reset(seed=int(be.last_seed[0]))
    past_end = []
    for step in range(1, 101):
        out = be.step_arrays(np.array([[FASTER]]))
        _, r, term, trunc, info = env.step(np.array([FASTER]))
        assert bool(out["done"][0]) == (term or trunc)
        # info's rewards are float32
        assert float(out["rewards"][0, 0]) == pytest.approx(float(info["agent_rewards"][0]),
                                                            abs=1e-6)
        if env.cavs[0].position[0] > 520 and not remove_exited:
            past_end.append(float(info["agent_rewards"][0]))
        if term or trunc:
            break
    for k in ("reward", "avg_speed", "steps", "success"):
        assert float(out["episode"][k][0]) == pytest.approx(float(info[k]), abs=1e-6)
    assert info["success"] and not info["collision"]
    if remove_exited:
        assert info["all_exited"] and step == info["steps"] < 100
    else:
        assert not info["all_exited"] and step == info["steps"] == 100
        assert len(past_end) >= 5 and past_end[-5:] == [1.0] * 5


def test_predictions_roll_the_road_on_as_the_env_does():
    """Scene.remove_exited carries the env's setting into the Safety Checker's and the tools'
    rollouts: a CAV 5 m before the road's end is still on the road 5 decisions later in the
    lineage's episode, and gone where vehicles leave; scenes of both kinds never stack."""
    import dataclasses

    from ldpd.teacher.vectorised import stack_scenes

    cfg = {"scenario": 1, "cav_range": [1, 1], "hv_range": [0, 0], "remove_exited": False}
    be = BatchedMergeEnv(cfg, num_envs=1, seed=5)
    while float(be.sim_state(0).x[0]) < 515:
        be.step_arrays(np.array([[FASTER]]))
    scene = be.scene(0)
    assert scene.remove_exited is False
    for keep, sc in ((True, scene), (False, dataclasses.replace(scene, remove_exited=True))):
        tr = P.predict(sc, [FASTER], 5)
        assert tr.x[-1, 0] > 520 and bool(tr.present[-1, 0]) is keep
        assert stack_scenes([sc]).sim_state().remove_exited is (not keep)
    with pytest.raises(ValueError, match="remove_exited"):
        stack_scenes([scene, dataclasses.replace(scene, remove_exited=True)])


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_target_speed_column_on_both_backends(backend):
    """env obs_target_speed=true: an 8th column, the ego's target speed over obs_scale.v (45) in
    its own row, 0 in the neighbours' rows and in empty slots; the other 7 columns are the
    paper's observation unchanged; the batched env's equals MergeEnv's along an episode in
    which the set points move (FASTER / SLOWER)."""
    base = {"scenario": 1, "density": "medium", "terminate_on": "never"}
    cfg = {**base, "obs_target_speed": True}
    env, plain = MergeEnv(cfg), MergeEnv(base)
    be = BatchedMergeEnv(cfg, num_envs=1, seed=0, array_backend=backend, pet=False)
    assert env.observation_space.shape[-1] == 8
    assert be.observation_spec["agents", "observation"].shape[-1] == 8
    env.reset(seed=7)
    plain.reset(seed=7)
    rng = np.random.default_rng(1)
    seen = set()
    for _ in range(40):
        obs = env._observe()
        alive = np.flatnonzero(env._alive)
        assert obs.shape == (env.n_slots, 5, 8)
        assert np.array_equal(obs[..., :7], plain._observe())
        ts = np.array([env.cavs[i].target_speed for i in alive])
        assert np.allclose(obs[alive, 0, 7] * 45.0, ts, atol=1e-5)
        assert set(np.round(ts, 6)) <= {10.0, 15.0, 20.0, 25.0, 30.0}
        seen |= set(np.round(ts, 6))
        assert (obs[:, 1:, 7] == 0).all()
        assert (obs[np.setdiff1d(np.arange(env.n_slots), alive)] == 0).all()
        be.load_state(0, SimState.from_env(env))
        assert np.allclose(np.asarray(be.observation()[0], dtype=np.float32), obs, atol=1e-6)
        a = _valid(rng, env.action_masks())
        env.step(a)
        plain.step(a)
        if env.done:
            break
    assert len(seen) >= 3  # the set points moved, so the column did


def test_target_speed_column_through_make_env_and_workers():
    """The column reaches the TorchRL env of each backend with the specs to match (the
    workers' shared buffers too), and a non-boolean value is refused by name."""
    from ldpd.envs.config import ConfigError

    for kw in ({"backend": "batched", "num_envs": 2}, {"backend": "batched", "num_envs": 2,
                                                         "workers": 2}):
        env = make_env(1, "easy", seed=0, obs_target_speed=True, **kw)
        try:
            check_env_specs(env)
            td = env.reset()
            obs = td["agents", "observation"]
            assert obs.shape[-1] == 8
            live = td["agents", "alive"]
            assert torch.all(obs[live][:, 0, 7] * 45 >= 10.0 - 1e-5)
        finally:
            env.close()
    with pytest.raises(ConfigError, match="obs_target_speed='yes': expected true or false"):
        MergeEnv({"obs_target_speed": "yes"})

"""env.workers: the batched backend's episodes stepped in worker processes (ldpd.sim.workers)
give the same rollouts as one process, per env the same scenes, and clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from ldpd.environment import make_env
from ldpd.envs.config import ConfigError
from ldpd.sim import SimState
from ldpd.sim.batched import BatchedMergeEnv
from ldpd.sim.workers import WorkerBatchedEnv

CFG = {"scenario": 2, "density": "medium", "terminate_on": "cav_crash"}


def _rollout(env, steps: int, seed: int = 0) -> list:
    """Random valid actions through TorchRL's step_and_maybe_reset (as a Collector)."""
    rng = np.random.default_rng(seed)
    td = env.reset()
    out = [td.clone()]
    for _ in range(steps):
        m = td["agents", "action_mask"].numpy()
        g = np.where(m, rng.gumbel(size=m.shape), -np.inf)
        td["agents", "action"] = torch.from_numpy(np.argmax(g, -1))
        nxt, td = env.step_and_maybe_reset(td)
        out.append(nxt["next"].clone())
        out.append(td.clone())
    return out


def _same(a, b) -> bool:
    for k in a.keys(True, True):
        x, y = a.get(k), b.get(k)
        if x.dtype.is_floating_point:
            if not torch.equal(torch.nan_to_num(x, nan=-7.0), torch.nan_to_num(y, nan=-7.0)):
                return False
        elif not torch.equal(x, y):
            return False
    return set(a.keys(True, True)) == set(b.keys(True, True))


@pytest.mark.parametrize("workers, regional", [(2, False), (3, True)])
def test_workers_give_the_rollouts_of_one_process(workers, regional):
    """7 envs (3 workers: an uneven 3/2/2 split), 40 steps with resets: every key of every
    tensordict equal to the single-process env's (with the regional reward too), episode
    seeds and per-env scenes too."""
    cfg = {**CFG, "regional_reward": regional}
    one = BatchedMergeEnv(cfg, num_envs=7, seed=11)
    many = WorkerBatchedEnv(cfg, num_envs=7, workers=workers, seed=11)
    try:
        ra, rb = _rollout(one, 40), _rollout(many, 40)
        assert len(ra) == len(rb) == 81
        assert all(_same(a, b) for a, b in zip(ra, rb))
        assert (("agents", "regional_reward") in ra[1].keys(True)) == regional
        finished = int(sum(t["done"].sum() for t in ra[1::2]))
        assert finished > 0  # resets happened inside the comparison
        assert (many.last_seed == one.last_seed).all() and (many.counter == one.counter).all()
        assert (many.n_cav == one.n_cav).all() and (many.n_hv == one.n_hv).all()
        for b in range(7):
            s1, s2 = one.scene(b), many.scene(b)
            assert np.array_equal(s1.x, s2.x) and np.array_equal(s1.vid, s2.vid)
            assert one.episode_pets(b) == many.episode_pets(b)
        if regional:  # the second reward is in the specs (checked last: it steps the env)
            check_env_specs(many)
    finally:
        many.close()


def test_worker_env_specs_seed_and_episode_seeds():
    env = make_env(1, "easy", num_envs=4, seed=3, backend="batched", workers=2)
    try:
        assert isinstance(env, WorkerBatchedEnv) and env.batch_size == torch.Size([4])
        check_env_specs(env)
        # explicit episode seeds: the same first scene as MergeEnv.reset(seed) for each env
        from ldpd.envs.merge import MergeEnv

        seeds = [5, 17, 29, 41]
        td = env.reset(env.reset().empty().set("episode_seed", torch.tensor(seeds)))
        assert list(env.last_seed) == seeds
        for b, s in enumerate(seeds):
            m = MergeEnv({"scenario": 1, "density": "easy"})
            m.reset(seed=s)
            assert np.array_equal(env.scene(b).x, m.scene().x)
        assert td["agents", "alive"].sum() == int(env.n_cav.sum())
        env.set_seed(3)
        a = env.reset()["agents", "observation"]
        env.set_seed(3)
        assert torch.equal(a, env.reset()["agents", "observation"])
    finally:
        env.close()


def test_load_state_and_worker_errors():
    from ldpd.envs.merge import MergeEnv

    env = WorkerBatchedEnv(CFG, num_envs=3, workers=2, seed=0)
    try:
        m = MergeEnv(CFG)
        m.reset(seed=8)
        env.load_state(2, SimState.from_env(m))  # env 2 is worker 1's second env
        assert np.array_equal(env.scene(2).x, m.scene().x)
        big = MergeEnv({"scenario": 2, "density": "hard"})
        big.reset(seed=1)
        with pytest.raises(RuntimeError, match=r"worker 1 failed during load_state\(2\).*ValueError"):
            env.load_state(2, SimState.from_env(big))
        with pytest.raises(IndexError, match="out of range 0..2"):
            env.scene(3)
        with pytest.raises(AttributeError, match="lives in the workers"):
            env.observation()  # the array-level API exists in the workers only
    finally:
        env.close()
    assert not any(p.is_alive() for p in env.__dict__.get("_procs", []))


@pytest.mark.parametrize("kwargs,match", [
    ({"workers": 0}, "workers=0"),
    ({"workers": 5}, r"1..num_envs \(4\)"),
    ({"workers": 2, "device": "meta"}, "runs on the CPU"),
])
def test_worker_config_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        WorkerBatchedEnv(CFG, num_envs=4, **kwargs)


def test_make_env_workers_on_highway_is_refused():
    with pytest.raises(ConfigError, match="with backend=highway use num_envs"):
        make_env(1, "easy", num_envs=2, workers=2)


def test_teacher_and_recorder_on_workers_match_one_process(tmp_path):
    """The expert teacher and the training recorder through the worker env: the same advice
    at every step and the same recorded frames as the single-process batched env."""
    from omegaconf import OmegaConf

    from ldpd.config import TeacherConfig
    from ldpd.environment import teacher_transform
    from ldpd.record import list_episodes, load_episode
    from ldpd.teacher.transform import make_teacher

    cfg = OmegaConf.structured(TeacherConfig(kind="expert"))
    runs = {}
    for workers in (1, 2):
        run_dir = tmp_path / f"w{workers}"
        env = make_env(1, "easy", num_envs=2, seed=4, backend="batched", workers=workers,
                       record={"run_dir": run_dir, "train_every": 1}, teacher=make_teacher(cfg))
        td = env.reset()
        adv = [td["agents", "teacher_action"].clone()]
        for _ in range(6):
            td["agents", "action"] = td["agents", "teacher_action"].clamp(min=1)
            _, td = env.step_and_maybe_reset(td)
            adv.append(td["agents", "teacher_action"].clone())
        stats = teacher_transform(env).teacher.stats_dict()
        env.close()
        for t in env.transform:
            if hasattr(t, "close"):
                t.close()
        runs[workers] = (adv, stats["teacher/decisions"], run_dir)
    (a1, d1, r1), (a2, d2, r2) = runs[1], runs[2]
    assert d1 == d2 == 14  # 2 envs x (reset + 6 steps)
    assert all(torch.equal(x, y) for x, y in zip(a1, a2))
    eps1 = sorted(i.episode for i in list_episodes(r1))
    eps2 = sorted(i.episode for i in list_episodes(r2))
    assert eps1 == eps2 == [1_000_000, 2_000_000]
    for eid in eps1:
        f1, f2 = load_episode(r1, eid)["frames"], load_episode(r2, eid)["frames"]
        assert len(f1) == len(f2) == 6
        for x, y in zip(f1, f2):
            assert np.array_equal(x["vehicles"]["x"], y["vehicles"]["x"])
            assert np.array_equal(x["teacher"]["action"], y["teacher"]["action"])


def test_cli_training_is_the_same_with_two_workers(tmp_path):
    """`env.workers=2`: the same seed trains the same policy as one process (metrics.csv and
    eval.json equal), since the workers play the same episodes."""
    import json
    import os
    import subprocess
    import sys

    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled",
           "LITELLM_LOCAL_MODEL_COST_MAP": "True"}
    env.pop("HYDRA_FULL_ERROR", None)
    out = {}
    for w in (1, 2):
        run_dir = tmp_path / f"w{w}"
        r = subprocess.run(
            [sys.executable, "-m", "ldpd.run", "experiment=smoke", "env.backend=batched",
             "env.num_envs=4", f"env.workers={w}", "train.episodes=8", "train.eval_every=8",
             "train.steps_per_batch=25", "eval.seeds=[0,1]", "+env.overrides.duration=8",
             f"hydra.run.dir={run_dir}"],
            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-3000:]
        out[w] = ((run_dir / "metrics.csv").read_text(),
                  json.loads((run_dir / "eval.json").read_text()))
    (m1, e1), (m2, e2) = out[1], out[2]
    drop = ("time", "sps", "SPS", "wall")

    def table(text):
        import csv
        import io

        rows = list(csv.DictReader(io.StringIO(text)))
        return [{k: v for k, v in r.items() if not any(d in k for d in drop)} for r in rows]

    assert len(table(m1)) >= 2 and table(m1) == table(m2)
    assert e1["reward"] == e2["reward"] and e1["success_rate"] == e2["success_rate"]


def test_a_dead_worker_is_a_clear_error():
    import os
    import signal

    env = WorkerBatchedEnv(CFG, num_envs=4, workers=2, seed=0)
    try:
        td = env.reset()
        os.kill(env._procs[1].pid, signal.SIGKILL)
        env._procs[1].join(timeout=5)
        td["agents", "action"] = torch.ones(4, env.n_agents, dtype=torch.int64)
        with pytest.raises(RuntimeError, match=r"batched worker 1 died during step \(exit code -9\)"):
            env.step(td)
    finally:
        env.close()


def test_scenes_of_several_envs_in_one_call_per_worker():
    one = BatchedMergeEnv(CFG, num_envs=5, seed=2)
    many = WorkerBatchedEnv(CFG, num_envs=5, workers=2, seed=2)
    try:
        order = [4, 0, 3, 1]  # across both workers, out of order
        for a, b in zip(one.scenes(order), many.scenes(order)):
            assert np.array_equal(a.x, b.x) and np.array_equal(a.vid, b.vid)
        assert [s.step for s in many.scenes([])] == []
        with pytest.raises(IndexError, match="out of range 0..4"):
            many.scenes([5])
    finally:
        many.close()


def test_workers_leave_ctrl_c_to_the_parent():
    """SIGINT (Ctrl-C reaches the whole process group) does not kill the workers: the parent
    decides, e.g. the trainer saves its checkpoint and closes the env."""
    import os
    import signal
    import time

    env = WorkerBatchedEnv(CFG, num_envs=4, workers=2, seed=0)
    try:
        td = env.reset()
        for p in env._procs:
            os.kill(p.pid, signal.SIGINT)
        time.sleep(0.3)
        assert all(p.is_alive() for p in env._procs)
        td["agents", "action"] = torch.ones(4, env.n_agents, dtype=torch.int64)
        assert env.step(td)["next", "agents", "observation"].shape[0] == 4
    finally:
        env.close()



def test_per_env_interface_is_the_one_of_one_process():
    """counts, scenes(None) and episode_end(b) on each done step through the workers equal the
    single-process env's; the worker env holds no simulation state of its own."""
    one = BatchedMergeEnv(CFG, num_envs=5, seed=6)
    many = WorkerBatchedEnv(CFG, num_envs=5, workers=2, seed=6)
    try:
        assert not isinstance(many, BatchedMergeEnv) and not hasattr(many, "st")
        assert many.num_envs == one.num_envs == 5 and many.spec_road == one.spec_road
        rng = np.random.default_rng(3)
        ta, tb = one.reset(), many.reset()
        ended = 0
        for _ in range(30):
            for a, b in zip(one.counts([3, 1]), many.counts([3, 1])):
                assert np.array_equal(a, b)
            assert [s.x.tolist() for s in one.scenes()] == [s.x.tolist() for s in many.scenes()]
            m = ta["agents", "action_mask"].numpy()
            act = torch.from_numpy(np.argmax(np.where(m, rng.gumbel(size=m.shape), -np.inf), -1))
            ta["agents", "action"], tb["agents", "action"] = act, act.clone()
            oa, ta = one.step_and_maybe_reset(ta)
            ob, tb = many.step_and_maybe_reset(tb)
            # step_and_maybe_reset has reset the done envs: their metrics are in the tensordict
            for b in oa["next", "done"].reshape(-1).nonzero().reshape(-1).tolist():
                ended += 1
                assert _same(oa["next", "episode"][b], ob["next", "episode"][b])
        assert ended > 0
        one.step(ta.set(("agents", "action"), torch.ones(5, one.n_agents, dtype=torch.int64)))
        many.step(tb.set(("agents", "action"), torch.ones(5, one.n_agents, dtype=torch.int64)))
        for b in range(5):  # the episode so far, from the arrays of the env's owner
            ea, eb = one.episode_end(b), many.episode_end(b)
            assert ea.keys() == eb.keys() and str(ea) == str(eb)
    finally:
        many.close()

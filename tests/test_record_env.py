"""Recording real env rollouts: what is read back equals what the env produced."""

import numpy as np
import torch

from ldpd.environment import make_env
from ldpd.evaluation import run_episodes
from ldpd.record import RunRecorder, list_episodes, load_episode


def test_recorded_episode_equals_env_states(tmp_path):
    env = make_env(2, "hard", seed=0)
    seen = []
    base = env.env

    def act(td, _env):
        td.set(("agents", "action"), torch.ones_like(td.get(("agents", "alive")), dtype=torch.int64))
        return td

    orig_scene = base.scene

    def spy():
        s = orig_scene()
        seen.append(s)
        return s

    base.scene = spy
    rec = RunRecorder(tmp_path)
    rec.start_run({"scenario": 2}, base.spec_road.to_dict())
    [metrics] = run_episodes(env, act, [7], recorder=rec)
    rec.close()
    [info] = list_episodes(tmp_path)
    assert info.steps == metrics["steps"] == len(seen)
    assert info.outcome == ("success" if metrics["success"] else "collision")
    ep = load_episode(tmp_path, info.episode)
    assert ep["road"]["length"] == 520.0 and len(ep["road"]["lanes"]) == 9
    for frame, scene in zip(ep["frames"], seen):
        v = frame["vehicles"]
        np.testing.assert_array_equal(v["x"], scene.x)
        np.testing.assert_array_equal(v["y"], scene.y)
        np.testing.assert_array_equal(v["speed"], scene.speed)
        np.testing.assert_array_equal(v["id"], scene.vid)
        assert v["lane"] == [scene.road.lanes[i].id for i in scene.lane]
        assert frame["agents"]["observation"].shape == (8, 5, 7)
        assert (frame["agents"]["action"][frame["agents"]["alive"]] == 1).all()
    assert ep["metrics"]["reward"] == metrics["reward"]


def test_recording_from_a_parallel_highway_batch(tmp_path):
    """The training recorder over highway worker processes (ParallelMergeEnv): the scenes and
    metrics come through the batch's public forwarding; env b writes train<b>_*, with the
    episode's steps and outcome as the worker's MergeEnv saw them."""
    from ldpd.environment import ParallelMergeEnv

    env = make_env(1, "easy", num_envs=2, seed=3,
                   record={"run_dir": str(tmp_path), "train_every": 1, "config": {}})
    assert isinstance(env.base_env, ParallelMergeEnv)

    def idle(td):
        td.set(("agents", "action"), torch.ones_like(td.get(("agents", "alive")), dtype=torch.int64))
        return td

    roll = env.rollout(100, idle, break_when_any_done=True)
    done = roll.get(("next", "done")).reshape(2, -1)
    steps = roll.get(("next", "episode", "steps")).reshape(2, -1)
    assert done[:, -1].any()  # an episode ended (crash or horizon): the rollout stopped there
    env.close()
    infos = {i.episode: i for i in list_episodes(tmp_path)}
    assert sorted(infos) == [1_000_000, 2_000_000]
    for b, eid in enumerate((1_000_000, 2_000_000)):
        ep = load_episode(tmp_path, eid)
        assert ep["meta"]["worker"] == b and len(ep["frames"]) == done.shape[1]
        if bool(done[b, -1]):  # the episode ended in the rollout: its metrics were recorded
            assert infos[eid].steps == int(steps[b, -1]) == len(ep["frames"])
            assert ep["metrics"]["steps"] == int(steps[b, -1])


def test_batched_evaluation_records_the_highway_episodes(tmp_path):
    """Three seeds as one batch (batched backend) and one by one (highway-env): the same
    episode files, frame for frame, and the same metrics (float64 on both)."""
    def idle(td, _env):
        td.set(("agents", "action"), torch.ones_like(td.get(("agents", "alive")), dtype=torch.int64))
        return td

    got = {}
    for backend, n in (("highway", 1), ("batched", 3)):
        env = make_env(2, "hard", num_envs=n, seed=0, backend=backend)
        rec = RunRecorder(tmp_path / backend)
        rec.start_run({"scenario": 2}, env.spec_road.to_dict())
        metrics = run_episodes(env, idle, [7, 8, 9], recorder=rec, episode_offset=5)
        rec.close()
        got[backend] = (metrics, list_episodes(tmp_path / backend))
    (mh, ih), (mb, ib) = got["highway"], got["batched"]
    assert [i.episode for i in ib] == [i.episode for i in ih] == [5, 6, 7]
    assert [m["seed"] for m in mb] == [7, 8, 9]
    for a, b, xa, xb in zip(ih, ib, mh, mb):
        assert (a.steps, a.outcome) == (b.steps, b.outcome)
        assert xb["reward"] == xa["reward"] and xb["steps"] == xa["steps"]
        fa = load_episode(tmp_path / "highway", a.episode)["frames"]
        fb = load_episode(tmp_path / "batched", b.episode)["frames"]
        assert len(fa) == len(fb) == a.steps
        for u, v in zip(fa, fb):
            np.testing.assert_array_equal(u["vehicles"]["id"], v["vehicles"]["id"])
            np.testing.assert_allclose(u["vehicles"]["x"], v["vehicles"]["x"], rtol=0, atol=1e-9)
            np.testing.assert_array_equal(u["agents"]["action"], v["agents"]["action"])

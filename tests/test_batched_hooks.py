"""The teacher transform, the Safety Checker shield and the MCAP training recorder on the batched
backend (``env.backend=batched``): the same numbers as on the highway backend."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import step_mdp

from ldpd.config import TeacherConfig
from ldpd.environment import make_env, teacher_transform
from ldpd.envs.torchrl_env import MergeTorchEnv
from ldpd.record import list_episodes, load_episode
from ldpd.record.transform import RecordTransform
from ldpd.sim.batched import BatchedMergeEnv
from ldpd.teacher.safety_checker import SafetyChecker
from ldpd.teacher.transform import TeacherExecutor, TeacherTransform, make_teacher

CONFIG = {"scenario": 1, "density": "easy"}
IDLE, FASTER = 1, 3


def expert_cfg():
    return OmegaConf.structured(TeacherConfig(kind="expert"))


def expert():
    return make_teacher(expert_cfg())


def decisions(t) -> int:
    return int(t.teacher.stats_dict()["teacher/decisions"])


def highway_on_seed(seed: int) -> MergeTorchEnv:
    """A highway env whose every reset plays episode ``seed``. (Through a TransformedEnv a reset
    tensordict's "episode_seed" does not reach the env: TorchRL keeps only the reset keys.)"""
    env = MergeTorchEnv(dict(CONFIG))
    env._rng = SimpleNamespace(integers=lambda *_: int(seed))
    return env


def advice(td, b: int) -> dict:
    return {k: td.get(("agents", f"teacher_{k}"))[b].clone()
            for k in ("action", "probs", "valid", "corrected")}


def assert_same_advice(got: dict, d) -> None:
    assert torch.equal(got["action"], torch.as_tensor(d.action, dtype=torch.int64))
    assert torch.equal(got["probs"], torch.as_tensor(d.probs, dtype=torch.float32))
    assert torch.equal(got["valid"], torch.as_tensor(d.valid, dtype=torch.bool))
    assert torch.equal(got["corrected"], torch.as_tensor(d.corrected, dtype=torch.bool))


def test_batched_teacher_asks_per_env_and_matches_highway():
    env = make_env(1, "easy", num_envs=3, seed=0, backend="batched", teacher=expert())
    base = env.base_env
    assert isinstance(base, BatchedMergeEnv)  # kept batched, not remade as a SerialEnv
    t = teacher_transform(env)
    td = env.reset()
    assert decisions(t) == 3  # one decision per env of the batch
    A = base.n_agents
    act, valid = td["agents", "teacher_action"], td["agents", "teacher_valid"]
    mask, alive = td["agents", "action_mask"], td["agents", "alive"]
    assert act.shape == (3, A) and torch.equal(valid, alive)  # advice for every alive CAV
    assert (act[~valid] == -1).all()
    assert mask.gather(-1, act.clamp(min=0).unsqueeze(-1)).squeeze(-1)[valid].all()
    probs = td["agents", "teacher_probs"][valid]
    assert torch.allclose(probs.sum(-1), torch.ones(len(probs)))
    # the same episode seed on the highway backend: the same scene, the same advice
    hw_teacher = make_teacher(expert_cfg())
    seeds0 = base.last_seed.copy()
    for b in range(3):
        hw = MergeTorchEnv(dict(CONFIG))
        hw.reset(TensorDict({"episode_seed": torch.tensor([int(seeds0[b])])}, []))
        np.testing.assert_array_equal(base.scenes([b])[0].x, hw.scene().x)
        d = hw_teacher.decide(hw.scene())
        assert_same_advice(advice(td, b), d)
        assert t.reasoning(b) == list(d.reasoning)
    before = [advice(td, b) for b in range(3)]
    # partial reset of env 1: only env 1 is asked, the others keep their advice
    # (as the collector does it: the last tensordict with a "_reset" mask)
    td2 = env.reset(td.clone().set("_reset", torch.tensor([[False], [True], [False]])))
    assert decisions(t) == 4
    assert base.last_seed[1] != seeds0[1] and (base.last_seed[[0, 2]] == seeds0[[0, 2]]).all()
    for b in (0, 2):
        for k, v in advice(td2, b).items():
            assert torch.equal(v, before[b][k])
    hw = MergeTorchEnv(dict(CONFIG))
    hw.reset(TensorDict({"episode_seed": torch.tensor([int(base.last_seed[1])])}, []))
    assert_same_advice(advice(td2, 1), hw_teacher.decide(hw.scene()))
    # a step asks every env once more
    td2["agents", "action"] = torch.where(td2["agents", "teacher_valid"],
                                          td2["agents", "teacher_action"], IDLE)
    env.step(td2)
    assert decisions(t) == 7
    t.active = False  # after the teaching phase: neutral advice, no call
    td3 = env.reset()
    assert decisions(t) == 7 and not td3["agents", "teacher_valid"].any()
    assert all(t.reasoning(b) is None for b in range(3))
    env.close()


def test_safety_checker_shields_batched_students_as_on_highway():
    """Students' actions through the Safety Checker (safety_check=true, no teacher): env b of the
    batch is shielded as its highway twin (same episode seed, same actions so far) is."""
    env = make_env(1, "hard", num_envs=3, seed=3, backend="batched")
    td = env.reset()
    A = env.n_agents
    hws = []
    for b in range(3):
        hw = MergeTorchEnv({"scenario": 1, "density": "hard"})
        hw.reset(TensorDict({"episode_seed": torch.tensor([int(env.last_seed[b])])}, []))
        hws.append(hw)
    for _ in range(5):  # all FASTER: the gaps close, and some actions become unsafe
        td["agents", "action"] = torch.full((3, A), FASTER)
        td = step_mdp(env.step(td))
        for hw in hws:
            hw.step(TensorDict({"agents": {"action": torch.full((A,), FASTER)}}, []))
    actor = SimpleNamespace(in_keys=[("agents", "observation")], out_keys=[("agents", "action")])
    ex = TeacherExecutor(actor, env, shield=SafetyChecker(n_step=5))
    changed = 0
    for a in range(5):
        td["agents", "action"] = torch.full((3, A), a, dtype=torch.int64)
        shielded = ex._shield(td)
        assert shielded.shape == (3, A)
        for b, hw in enumerate(hws):
            np.testing.assert_array_equal(env.scene(b).x, hw.scene().x)
            res = SafetyChecker(n_step=5).check(hw.scene(), np.full(A, a))
            np.testing.assert_array_equal(shielded[b].numpy(), res.actions)
        changed += int(((shielded != a) & td["agents", "alive"]).sum())
    assert changed == 4  # one override each for LANE_LEFT, IDLE, LANE_RIGHT and FASTER


def _run_until_each_done_once(env, act):
    """Step (never reset) until every env of the batch has finished one episode; returns each
    env's done-step ("episode", k) values and its step count."""
    B = env.batch_size[0]
    td = env.reset()
    ends: list[dict | None] = [None] * B
    while any(e is None for e in ends):
        td["agents", "action"] = act(td)
        td = env.step(td)
        done = td["next", "done"].reshape(-1)
        for b in done.nonzero().reshape(-1).tolist():
            if ends[b] is None:
                ends[b] = {k: float(v[b]) for k, v in td["next", "episode"].items()}
        td = step_mdp(td)
    return ends


def test_recording_two_batched_envs(tmp_path):
    env = make_env(1, "easy", num_envs=2, seed=0, backend="batched",
                   record={"run_dir": str(tmp_path), "train_every": 1, "config": CONFIG})
    assert isinstance(env, TransformedEnv) and isinstance(env.transform, RecordTransform)
    base = env.base_env
    seen: list[list] = [[], []]
    orig = base.scenes

    def spy(envs=None):
        out = orig(envs)
        for b, s in zip(envs, out):
            seen[b].append(s)
        return out

    base.scenes = spy
    rng = torch.Generator().manual_seed(0)
    ends = _run_until_each_done_once(
        env, lambda td: torch.randint(0, 5, td["agents", "alive"].shape, generator=rng))
    n_hv = [int(x) for x in base.n_hv]
    env.close()
    files = sorted(p.name for p in (tmp_path / "mcap").glob("*.mcap"))
    assert files == ["train0_1000000.mcap", "train1_2000000.mcap"]
    infos = {i.episode: i for i in list_episodes(tmp_path)}
    assert sorted(infos) == [1_000_000, 2_000_000]
    for b, eid in enumerate((1_000_000, 2_000_000)):
        ep = load_episode(tmp_path, eid)
        steps = int(ends[b]["steps"])
        assert infos[eid].steps == len(ep["frames"]) == steps == len(seen[b]) > 0
        assert ep["meta"]["worker"] == b and ep["meta"]["train_episode"] == 0
        assert ep["meta"]["n_hv"] == n_hv[b] and ep["meta"]["n_cav"] == int(ends[b]["n_cav"])
        for i, (frame, scene) in enumerate(zip(ep["frames"], seen[b])):
            assert frame["step"] == i + 1
            np.testing.assert_array_equal(frame["vehicles"]["x"], scene.x)
            np.testing.assert_array_equal(frame["vehicles"]["id"], scene.vid)
            assert "teacher" not in frame
        m = ep["metrics"]
        for k, v in ends[b].items():
            assert m[k] == pytest.approx(v, rel=1e-6, nan_ok=True), k
        assert m["n_hv"] == n_hv[b] and isinstance(m["pet"], list)
        assert infos[eid].outcome == ("collision" if ends[b]["collision"] else "success")


def test_batched_recorded_frames_equal_highway_ones(tmp_path):
    """Env 1 of a batch with the teacher and its highway twin (worker 1, same episode seed, same
    executed actions) write the same frames (vehicles, agents, teacher) and metric names."""
    bdir, hdir = tmp_path / "batched", tmp_path / "highway"
    rec = {"run_dir": str(bdir), "train_every": 1, "config": CONFIG}
    benv = make_env(1, "easy", num_envs=2, seed=0, backend="batched", record=rec,
                    teacher=expert())
    base = benv.base_env
    td = benv.reset()
    hw = highway_on_seed(int(base.last_seed[1]))
    advice_t = TeacherTransform(expert(), hw.n_agents)
    henv = TransformedEnv(hw, Compose(RecordTransform(str(hdir), 1, CONFIG,
                                                      reasoning=advice_t.reasoning), advice_t))
    htd = henv.reset()
    assert torch.equal(htd["agents", "teacher_action"], td["agents", "teacher_action"][1])
    steps = 0
    while True:
        act = torch.where(td["agents", "teacher_valid"], td["agents", "teacher_action"], IDLE)
        td["agents", "action"] = act
        htd["agents", "action"] = act[1].clone()
        td, htd = benv.step(td), henv.step(htd)
        steps += 1
        if bool(td["next", "done"][1]):
            assert bool(htd["next", "done"])
            break
        td, htd = step_mdp(td), step_mdp(htd)
    benv.close()
    henv.close()
    # the highway twin is a one-env run: its env is env 0 (ids 1 000 000 + k)
    b_ep, h_ep = load_episode(bdir, 2_000_000), load_episode(hdir, 1_000_000)
    assert len(b_ep["frames"]) == len(h_ep["frames"]) == steps > 0
    assert b_ep["meta"]["worker"] == 1 and h_ep["meta"]["worker"] == 0
    assert {**b_ep["meta"], "worker": 0} == h_ep["meta"]
    for bf, hf in zip(b_ep["frames"], h_ep["frames"]):
        assert bf["step"] == hf["step"]
        assert set(bf) == set(hf) and "teacher" in bf
        for k in hf["vehicles"]:
            np.testing.assert_array_equal(np.asarray(bf["vehicles"][k]),
                                          np.asarray(hf["vehicles"][k]), err_msg=k)
        for k in hf["agents"]:
            np.testing.assert_allclose(bf["agents"][k], hf["agents"][k], rtol=1e-6, err_msg=k)
        np.testing.assert_array_equal(bf["teacher"]["action"], hf["teacher"]["action"])
        np.testing.assert_array_equal(bf["teacher"]["corrected"], hf["teacher"]["corrected"])
        assert list(bf["teacher"]["reasoning"]) == list(hf["teacher"]["reasoning"])
    bm, hm = b_ep["metrics"], h_ep["metrics"]
    assert set(bm) == set(hm)
    for k in ("success", "collision", "n_cav", "n_hv", "steps", "all_exited"):
        assert bm[k] == hm[k], k
    for k in ("reward", "avg_speed", "avg_pet"):
        assert bm[k] == pytest.approx(hm[k], rel=1e-5, nan_ok=True), k
    assert bm["pet"] == pytest.approx(hm["pet"])


def test_cli_ldpd_on_the_batched_backend(tmp_path):
    run_dir = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled",
           "LITELLM_LOCAL_MODEL_COST_MAP": "True"}
    env.pop("HYDRA_FULL_ERROR", None)
    r = subprocess.run(
        [sys.executable, "-m", "ldpd.run", "experiment=smoke", "algo=ldpd", "teacher=expert",
         "env.backend=batched", "env.num_envs=2", "train.episodes=2", "teaching.episodes=2",
         "train.eval_every=2", "train.steps_per_batch=20", "eval.seeds=[0]",
         "record.train_every=1", f"hydra.run.dir={run_dir}"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    with (run_dir / "metrics.csv").open() as f:
        table = list(csv.DictReader(f))
    assert int(table[-1]["episode"]) >= 2
    assert float(table[-1]["teacher/decisions"]) > 0
    train = sorted((run_dir / "mcap").glob("train*.mcap"))
    assert {p.name.split("_")[0] for p in train} == {"train0", "train1"}
    infos = [i for i in list_episodes(run_dir) if i.episode >= 1_000_000]
    done = [i for i in infos if i.outcome != "incomplete"]
    assert done and all(i.steps > 0 for i in done)
    frames = [fr for i in done for fr in load_episode(run_dir, i.episode)["frames"]]
    assert any("teacher" in fr for fr in frames)  # recorded while teaching

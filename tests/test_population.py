"""A population of runs in one process gives every run what it gets alone (ldpd.population)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ldpd.config import ExperimentConfigError, compose_config
from ldpd.population import train_population
from ldpd.record import list_episodes, load_episode
from ldpd.trainer import Trainer

# 40-step episodes: equality to the runs alone does not need the 100-step horizon
BASE = ["experiment=smoke", "env.num_envs=2", "train.progress=none", "+env.overrides.duration=8"]
# timings, and the teacher's clocks, are the only columns that may differ
TIMED = {"sps"}


def _rows(d: Path) -> list[dict]:
    with (d / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def _same_run(a: Path, b: Path) -> None:
    assert (a / "eval.json").read_text() == (b / "eval.json").read_text()
    ra, rb = _rows(a), _rows(b)
    assert len(ra) == len(rb) >= 2  # episode 0 and at least the end
    for x, y in zip(ra, rb):
        assert x.keys() == y.keys()
        for k in x:
            if k in TIMED or k.endswith("_s") or "latency" in k:
                continue
            assert x[k] == y[k], (a.name, x["episode"], k)
    ea, eb = list_episodes(a), list_episodes(b)  # MCAP: the same episodes, frame for frame
    assert [(e.episode, e.steps, e.outcome) for e in ea] == [(e.episode, e.steps, e.outcome)
                                                             for e in eb]
    for e in ea:
        fa, fb = load_episode(a, e.episode)["frames"], load_episode(b, e.episode)["frames"]
        for u, v in zip(fa, fb):
            np.testing.assert_array_equal(u["vehicles"]["x"], v["vehicles"]["x"])
            np.testing.assert_array_equal(u["agents"]["action"], v["agents"]["action"])


# MAPPO on the team reward and MAACKTR on the regional one (which the shared env then gives
# every run) next to MAA2C on its own reward, each as it trains alone; LDPD on two seeds:
# the teacher acting for 2 episodes, and the students acting while taught for 3, so the
# second batch has one run taught and both sampling as their actors (the stacked forward)
POPULATIONS = {"plain": [("maa2c", 0, []), ("mappo", 2000, ["algo.reward_type=global"]),
                         ("maacktr", 0, ["algo.reward_type=regional"])],
               "ldpd": [("ldpd", 0, ["teaching.episodes=2"]),
                        ("ldpd", 2021, ["teaching.execute=student"])],
               # a population of one (a sweep's lone run of its env, or the one run a resume
               # left): its policy too must act in the run's streams, not the process's
               "one": [("maa2c", 0, [])]}


@pytest.mark.parametrize("population", list(POPULATIONS))
def test_a_population_of_every_algorithm_equals_the_runs_alone(tmp_path, population):
    """Five runs as two populations, each in one env of K x 2 envs, bit for bit as alone:
    MAA2C, MAPPO and MAACKTR (plain actors: one stacked forward for the three), and LDPD on
    two seeds (while a teacher acts: each run's own policy; once none does: the stacked
    forward; the teacher's schedule and its Safety Checker's noise per run)."""
    runs = POPULATIONS[population]
    cfgs = [compose_config(BASE + [f"algo={a}", f"seed={s}"] + x) for a, s, x in runs]
    dirs = [tmp_path / f"pop_{a}_{s}" for a, s, _ in runs]
    results = train_population(cfgs, dirs)
    for (a, s, x), d, r in zip(runs, dirs, results):
        alone = tmp_path / f"alone_{a}_{s}"
        got = Trainer(compose_config(BASE + [f"algo={a}", f"seed={s}"] + x), alone).train()
        assert json.dumps(got, sort_keys=True) == json.dumps(r, sort_keys=True)  # NaN PET
        _same_run(d, alone)
    if population == "ldpd":
        ldpd0, ldpd2021 = tmp_path / "pop_ldpd_0", tmp_path / "pop_ldpd_2021"
        assert json.loads((ldpd0 / "eval.json").read_text())["teacher_model"] == "ldpd_expert/v1"
        # the two LDPD runs were taught with their own seeds: not the same run twice
        assert _rows(ldpd0)[1]["train_reward"] != _rows(ldpd2021)[1]["train_reward"]


def _act(policy, runs, states, td, stacked):
    """One sampled step of a PopulationPolicy from the runs' saved streams, through the
    stacked forward (``stacked``) or the per-run loop (None): logits, actions, log-probs."""
    from tensordict.nn import InteractionType, set_interaction_type

    from ldpd.vocab import ACTION, ACTION_LOG_PROB, LOGITS

    for r, state in zip(runs, states):
        r.rng.state = state
    policy.stacked = stacked
    with set_interaction_type(InteractionType.RANDOM):
        out = policy(td.clone())
    return [out.get(k) for k in (LOGITS, ACTION, ACTION_LOG_PROB)]


def test_plain_actors_of_a_population_act_in_one_stacked_forward():
    """PopulationPolicy takes the stacked path for plain actors, and it gives what the per-run
    loop gives (logits, actions, log-probs) from the same random streams, bit for bit; the
    stacked weights follow an optimiser step made in place."""
    import torch
    from tensordict import TensorDict

    from ldpd.students.networks import ActorNet, StackedActors, make_actor
    from ldpd.trainer import PopulationPolicy, RNGStreams
    from ldpd.vocab import ACTION_MASK, OBSERVATION

    class Run:  # what PopulationPolicy reads of a trainer
        def __init__(self, seed, masked=True):
            torch.manual_seed(seed)
            self.actor, self.rng = make_actor((5, 7), 5, [64, 64], masked), RNGStreams()
            self.device = torch.device("cpu")

        def _policy(self):
            return self.actor

        def streams(self):
            return self.rng.active()

    # run 2 with algo.action_masking=false (the lineage's): its actor ignores the mask
    runs = [Run(0), Run(1), Run(2, masked=False)]
    policy = PopulationPolicy(runs, 2)  # 3 runs x 2 envs, 4 agent slots
    assert policy.stacked is not None and policy.masked == [True, True, False]
    torch.manual_seed(9)
    mask = torch.rand(6, 4, 5) > 0.4
    mask[..., 1] = True  # IDLE is always allowed
    td = TensorDict({OBSERVATION: torch.randn(6, 4, 5, 7), ACTION_MASK: mask}, [6])

    states = [r.rng.state for r in runs]
    fast, slow = (_act(policy, runs, states, td, s) for s in (policy.stacked, None))
    assert all(torch.equal(a, b) for a, b in zip(fast, slow))
    allowed = mask.gather(-1, fast[1].unsqueeze(-1)).squeeze(-1)
    assert allowed[:4].all()  # the masked runs draw only allowed actions
    assert not allowed[4:].all()  # the unmasked one draws some the env would ignore

    nets = [r.actor.module[0].module for r in runs]
    stacked = StackedActors(nets)
    obs = td.get(OBSERVATION)
    got = stacked.logits(obs)
    with torch.no_grad():  # an optimiser step in place: the stacked weights follow
        nets[1].net[0].weight.add_(0.5)
        moved = nets[1](obs[2:4])
    assert torch.equal(stacked.logits(obs)[2:4], moved) and not torch.equal(moved, got[2:4])
    assert not StackedActors.compatible([nets[0], ActorNet((5, 7), 5, [32])])


def test_ldpd_runs_take_the_stacked_forward_only_while_no_teacher_acts():
    """LDPD runs' policies (teacher executors, no shield) sample in the stacked forward while
    their teacher does not act, with the per-run loop's outputs bit for bit; once one run's
    teacher acts, every run takes the loop and that run gets the teacher's actions."""
    import torch
    from tensordict import TensorDict

    from ldpd.students.networks import make_actor
    from ldpd.teacher.transform import TeacherExecutor
    from ldpd.trainer import PopulationPolicy, RNGStreams
    from ldpd.vocab import ACTION_MASK, ALIVE, OBSERVATION, TEACHER_ACTION, TEACHER_VALID

    class Advice:  # what an executor reads of its run's teaching: is it being taught now
        active = False

    class Run:
        def __init__(self, seed, execute):
            torch.manual_seed(seed)
            self.advice = Advice()
            self.policy = TeacherExecutor(make_actor((5, 7), 5, [32, 32]), None, self.advice,
                                          execute=execute)
            self.rng, self.device = RNGStreams(), torch.device("cpu")

        def _policy(self):
            return self.policy

        def streams(self):
            return self.rng.active()

    runs = [Run(0, "teacher"), Run(1, "student")]
    policy = PopulationPolicy(runs, 2)
    stacked = policy.stacked
    assert stacked is not None
    td = TensorDict({OBSERVATION: torch.randn(4, 4, 5, 7),
                     ACTION_MASK: torch.ones(4, 4, 5, dtype=torch.bool),
                     ALIVE: torch.ones(4, 4, dtype=torch.bool),
                     TEACHER_ACTION: torch.full((4, 4), 4),
                     TEACHER_VALID: torch.ones(4, 4, dtype=torch.bool)}, [4])
    states = [r.rng.state for r in runs]
    calls = []
    stacked_forward = policy._stacked_forward
    policy._stacked_forward = lambda t: calls.append(1) or stacked_forward(t)

    runs[1].advice.active = True  # run 1 is taught, but its students act: still stacked
    fast = _act(policy, runs, states, td, stacked)
    assert calls == [1]
    slow = _act(policy, runs, states, td, None)
    assert all(torch.equal(a, b) for a, b in zip(fast, slow))
    runs[0].advice.active = True  # run 0's teacher acts now: the per-run loop for all
    taught = _act(policy, runs, states, td, stacked)
    assert calls == [1]
    assert (taught[1][:2] == 4).all() and torch.equal(taught[1][2:], slow[1][2:])


def test_runs_that_cannot_share_an_env_are_refused():
    with pytest.raises(ExperimentConfigError, match="density"):
        train_population([compose_config(BASE + ["density=easy"]),
                          compose_config(BASE + ["density=hard"])], ["/tmp/x", "/tmp/y"])
    with pytest.raises(ExperimentConfigError, match="env.backend=batched"):
        train_population([compose_config(BASE + ["env.backend=highway"])] * 2, ["/tmp/x", "/tmp/y"])


def test_the_population_launcher_runs_skips_and_resumes(tmp_path):
    """hydra/launcher=population: each job's own run directory; two densities cannot share an
    env, so two populations, here trained at once in two processes; run again, the finished
    runs are skipped and a run cut short resumes from its checkpoint."""
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "ldpd.run", "-m", "experiment=smoke", "density=easy,hard",
           "env.num_envs=2", "hydra/launcher=population", "hydra.launcher.processes=2",
           f"hydra.sweep.dir={sweep}", "train.progress=log", "+env.overrides.duration=8"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    dirs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert [p.name for p in dirs] == ["0_maa2c_s1_easy_seed0", "1_maa2c_s1_hard_seed0"]
    for d in dirs:
        assert (d / ".hydra" / "config.yaml").exists() and (d / "eval.json").exists()
    assert json.loads((dirs[1] / "eval.json").read_text())["density"] == "hard"
    first = (dirs[1] / "eval.json").read_text()
    (dirs[1] / "eval.json").unlink()  # as if killed after its last checkpoint
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "0_maa2c_s1_easy_seed0: finished before, skipped" in r.stdout
    assert "resumed from" in r.stdout and "population of 1 run: 1_maa2c_s1_hard_seed0" in r.stdout
    assert json.loads((dirs[1] / "eval.json").read_text()) == json.loads(first)


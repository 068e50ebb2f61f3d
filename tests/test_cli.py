"""The platform as a user runs it: python -m ldpd.run / ldpd.evaluate through Hydra."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

REQUIRED_COLUMNS = ["episode", "frames", "eval_reward", "collision_rate", "success_rate",
                    "avg_speed", "avg_pet", "wall_s"]
EVAL_KEYS = {"algo", "scenario", "density", "seed", "episodes", "reward", "reward_std",
             "collision_rate", "success_rate", "avg_speed", "avg_pet"}


def cli(module: str, *args: str, cwd: Path, env_extra: dict | None = None, timeout: int = 300):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled",
           "LITELLM_LOCAL_MODEL_COST_MAP": "True", **(env_extra or {})}
    env.pop("HYDRA_FULL_ERROR", None)
    return subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def train(tmp: Path, name: str, *args: str) -> Path:
    run_dir = tmp / name
    r = cli("ldpd.run", "experiment=smoke", f"hydra.run.dir={run_dir}", *args, cwd=tmp)
    assert r.returncode == 0, r.stderr[-3000:]
    return run_dir


def rows(run_dir: Path) -> list[dict]:
    with (run_dir / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


# highway-env itself (the pinned numbers below were made on it; the default is batched), its
# 20 m/s lanes (the pins predate env.speed_limit=30), argmax evaluations (they predate the
# sampled default) and vehicles that leave at the road's end (they predate the lineage's end)
OLD_DEFAULTS = ("env.speed_limit=20", "eval.deterministic=true", "env.remove_exited=true")
HIGHWAY = ("env.backend=highway", *OLD_DEFAULTS)
# 40-step episodes for the tests of plumbing (resume, sweeps, loggers, the teacher's requests):
# what they check does not need the 100-step horizon, and the suite's time does
SHORT = "+env.overrides.duration=8"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("runs")
    return tmp, {algo: train(tmp, algo, f"algo={algo}", *HIGHWAY)
                 for algo in ("maa2c", "mappo", "maacktr")}


@pytest.mark.parametrize("algo", ["maa2c", "mappo", "maacktr"])
def test_smoke_run_writes_the_run_directory(runs, algo):
    _, dirs = runs
    d = dirs[algo]
    assert (d / ".hydra" / "config.yaml").exists() and (d / ".hydra" / "overrides.yaml").exists()
    table = rows(d)
    assert set(REQUIRED_COLUMNS) <= set(table[0])
    assert [int(r["episode"]) for r in table] == [0, 3, 6]  # eval_every=3 of 6 episodes
    assert int(table[-1]["frames"]) > 0 and float(table[-1]["wall_s"]) > 0
    result = json.loads((d / "eval.json").read_text())
    assert EVAL_KEYS <= set(result)
    assert result["algo"] == algo and result["episodes"] == 2  # smoke: 2 final seeds
    assert 0 <= result["success_rate"] <= 1 and 0 <= result["collision_rate"] <= 1
    assert result["success_rate"] + result["collision_rate"] == pytest.approx(1.0)
    assert (d / "checkpoints" / "last.pt").exists() and (d / "checkpoints" / "best.pt").exists()
    assert len(list((d / "mcap").glob("*.mcap"))) >= 3 * 1 + 2  # eval points + final seeds


def test_same_seed_same_eval_json(tmp_path):
    """Same seed, same run: eval.json and every metrics.csv figure but the clocks."""
    def untimed(d):
        return [{k: v for k, v in r.items() if not k.endswith("_s") and k != "sps"} for r in rows(d)]

    one, again, other = (train(tmp_path, name, "train.episodes=3", SHORT, f"seed={seed}")
                         for name, seed in (("one", 0), ("again", 0), ("other", 1)))
    assert (again / "eval.json").read_text() == (one / "eval.json").read_text()
    assert untimed(again) == untimed(one) and len(untimed(one)) == 2
    assert (other / "eval.json").read_text() != (one / "eval.json").read_text()


def test_resume_continues_metrics(tmp_path):
    first = train(tmp_path, "first", "train.episodes=3", SHORT)
    assert [int(r["episode"]) for r in rows(first)] == [0, 3]
    second = train(tmp_path, "second", "train.episodes=6", f"resume={first}", SHORT)
    table = rows(second)
    assert [int(r["episode"]) for r in table] == [0, 3, 6]
    assert table[0] == rows(first)[0]  # copied, not recomputed
    assert float(table[-1]["wall_s"]) > float(table[1]["wall_s"])
    assert json.loads((second / "eval.json").read_text())["episodes"] == 2
    # a run evaluated with argmax actions (every run before the sampled default) does not go
    # on sampled: one line that says what to add
    r = cli("ldpd.run", "experiment=smoke", "train.episodes=6", f"resume={first}", SHORT,
            "eval.deterministic=true", f"hydra.run.dir={tmp_path}/third", cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "ran with eval.deterministic=False, this run says eval.deterministic=True" in r.stderr
    assert "add eval.deterministic=false" in r.stderr
    assert not (tmp_path / "third" / "metrics.csv").exists()
    # nor does a run whose vehicles left at the road's end (every run before the seventh
    # session) go on in the lineage's episode, or the other way round
    r = cli("ldpd.run", "experiment=smoke", "train.episodes=6", f"resume={first}", SHORT,
            "env.remove_exited=true", f"hydra.run.dir={tmp_path}/fourth", cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "ran with env.remove_exited=False, this run says env.remove_exited=True" in r.stderr
    assert "add env.remove_exited=false" in r.stderr
    # nor does any other setting that shapes the run (a forgotten override on resume): the
    # learning rate and the teaching length are named with the values to add back
    r = cli("ldpd.run", "experiment=smoke", "train.episodes=6", f"resume={first}", SHORT,
            "algo.lr=0.001", "teaching.episodes=7", f"hydra.run.dir={tmp_path}/fifth",
            cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "ran with algo.lr=0.0005, teaching.episodes=3, this run says algo.lr=0.001, teaching.episodes=7" in r.stderr
    assert "add algo.lr=0.0005 teaching.episodes=3 to go on" in r.stderr
    # while how it is run and logged may change
    sixth = train(tmp_path, "sixth", "train.episodes=6", f"resume={first}", SHORT,
                  "train.progress=none", "record.train_every=0", "env.workers=2")
    assert [int(r["episode"]) for r in rows(sixth)] == [0, 3, 6]


def test_resume_bad_path_is_one_clear_line(tmp_path):
    r = cli("ldpd.run", "experiment=smoke", f"resume={tmp_path}/nope",
            f"hydra.run.dir={tmp_path}/x", cwd=tmp_path)
    assert r.returncode == 2 and "nope" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_sweep_two_seeds(tmp_path, launcher):
    sweep = tmp_path / "sweep"
    r = cli("ldpd.run", "-m", "seed=0,1", "experiment=smoke", "train.episodes=3", SHORT,
            "eval.seeds=[0]", f"hydra/launcher={launcher}", f"hydra.sweep.dir={sweep}",
            *(["hydra.launcher.n_jobs=2"] if launcher == "joblib" else
              ["hydra.launcher.timeout_min=5"]), cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    results = sorted(sweep.glob("*/eval.json"))
    assert len(results) == 2
    seeds = sorted(json.loads(p.read_text())["seed"] for p in results)
    assert seeds == [0, 1]


@pytest.mark.parametrize("override, words, rc", [
    ("algo=foo", ["algo/foo", "maa2c", "mappo", "maacktr"], 1),
    ("density=extreme", ["density='extreme'", "easy, medium, hard"], 2),
    ("scenario=3", ["scenario=3", "1, 2"], 2),
    ("algo.lr=-1", ["algo.lr=-1", "> 0"], 2),
    ("teacher.kind=oracle", ["teacher.kind", "oracle", "none, expert, llm"], 1),  # an Enum
    ("algo.kfac.lr=1", ["algo.kfac", "MAA2CConfig"], 1),  # K-FAC is MAACKTR's
    ("+algo.kfac.lr=1", ["algo.kfac", "not a key of MAA2CConfig", "allowed: name, gamma"], 2),
    ("teacher.use_tools=sometimes", ["teacher.use_tools='sometimes'", "auto, true, false"], 2),
    ("safety_check=true", ["safety_check"], 1),  # now safety.students
    ("+env.overrides.lane_widht=3", ["lane_widht", "lane_width"], 2),
    ("env.workers=2 env.backend=highway", ["env.workers=2", "env.backend=batched"], 2),
    ("env.workers=0", ["env.workers=0", "> 0"], 2),
    ("eval.interval_seeds=random", ["eval.interval_seeds='random'", "fixed, rotating"], 2),
    ("env.traffic=marl_cavs", ["traffic='marl_cavs'", "paper, lineage"], 2),
    ("algo=ldpd teaching.lambda_floor=20", ["teaching.lambda_floor=20", "teaching.lambda0=10"], 2),
    ("algo=ldpd teaching.lambda_floor=1", ["teaching.lambda_floor=1", "teaching.execute=student"], 2),
    ("algo=ldpd teaching.execute=student teaching.lambda_floor_until=5000",
     ["teaching.lambda_floor_until=5000", "teaching.lambda_floor > 0"], 2),
    ("algo=ldpd teaching.execute=student teaching.lambda_floor=1 teaching.lambda_floor_until=2",
     ["teaching.lambda_floor_until=2", "teaching.episodes=3"], 2),
])
def test_bad_overrides_fail_before_work(tmp_path, override, words, rc):
    r = cli("ldpd.run", *override.split(), "experiment=smoke", f"hydra.run.dir={tmp_path}/bad",
            cwd=tmp_path)
    assert r.returncode == rc
    for w in words:
        assert w in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "bad" / "metrics.csv").exists()


def test_evaluate_checkpoint_on_another_density(runs):
    tmp, dirs = runs
    out = tmp / "cross"
    r = cli("ldpd.evaluate", f"checkpoint={dirs['maa2c']}", "density=medium",
            "eval.seeds=[0,20,40]", f"hydra.run.dir={out}", cwd=tmp)
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads((out / "eval.json").read_text())
    assert result["density"] == "medium" and result["trained_on"]["density"] == "easy"
    assert result["episodes"] == 3 and result["algo"] == "maa2c"
    # the report's name of what was trained (its lanes at 20 m/s are a variant), evaluated here
    # with sampled actions (the default), so not [eval.deterministic=True]
    method = result["trained_on"]["method"]
    assert method.startswith("maa2c[") and "env.speed_limit=20.0" in method
    assert "eval.deterministic" not in method
    bad = cli("ldpd.evaluate", f"checkpoint={tmp}/missing.pt", f"hydra.run.dir={out}2", cwd=tmp)
    assert bad.returncode == 2 and "missing.pt" in bad.stderr and "Traceback" not in bad.stderr
    (tmp / "junk.pt").write_text("not a checkpoint")
    junk = cli("ldpd.evaluate", f"checkpoint={tmp}/junk.pt", f"hydra.run.dir={out}3", cwd=tmp)
    assert junk.returncode == 2 and "junk.pt" in junk.stderr and "Traceback" not in junk.stderr


def test_evaluate_takes_the_checkpoints_observation(tmp_path):
    """A run trained with env.overrides.obs_target_speed=true (8 observation columns) evaluates
    as it was trained without naming the key again (the same reward on the same seeds as its
    own final evaluation), and with the key set apart fails with the key and value named."""
    run = train(tmp_path, "ts", "train.episodes=3", SHORT, "+env.overrides.obs_target_speed=true")
    own = json.loads((run / "eval.json").read_text())
    out = tmp_path / "again"
    r = cli("ldpd.evaluate", f"checkpoint={run}", SHORT, "eval.seeds=[0,20]", f"hydra.run.dir={out}",
            cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    again = json.loads((out / "eval.json").read_text())
    assert again["reward"] == pytest.approx(own["reward"], abs=1e-9)
    assert "env.obs_target_speed=True" in again["trained_on"]["method"]
    bad = cli("ldpd.evaluate", f"checkpoint={run}", SHORT, "+env.overrides.obs_target_speed=false",
              f"hydra.run.dir={out}2", cwd=tmp_path)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert "(5, 7)" in bad.stderr and "env.overrides.obs_target_speed=True" in bad.stderr


def test_evaluate_counts_a_key_set_under_an_observation_key_as_set():
    """ldpd.evaluate keeps a checkpoint's observation key unless the command sets it, also
    through a sub-key (obs_scale.v), so the checkpoint's value never replaces it silently."""
    from ldpd.evaluate import _overridden

    scale = ("env.overrides.obs_scale",)
    assert _overridden(scale, ["env.overrides.obs_scale.v=40"])
    assert _overridden(scale, ["+env.overrides.obs_scale={x:100}"])
    assert _overridden(scale, ["~env.overrides.obs_scale"])
    assert not _overridden(scale, ["env.overrides.obs_scale_extra=1", "density=hard"])
    assert not _overridden(scale, ["env.overrides.obs_clip=false"])
    assert _overridden(("density",), ["density=hard"]) and not _overridden(("density",), [])


def test_evaluate_names_the_training_env_it_does_not_run():
    """A checkpoint trained with MARL_CAVs' traffic counts (env.overrides.cav_range / hv_range),
    scored without them, says so (warning and eval.json's trained_on); observation keys and the
    run env keys are carried, so they never count; the same values given again do not count."""
    from omegaconf import OmegaConf

    from ldpd.evaluate import not_carried

    trained = {"cav_range": [1, 3], "hv_range": [1, 3], "obs_target_speed": True,
               "remove_exited": False}
    assert not_carried(trained, {}) == {"cav_range": ([1, 3], None), "hv_range": ([1, 3], None)}
    now = OmegaConf.create({"cav_range": [1, 3], "hv_range": [2, 4]})
    assert not_carried(trained, dict(now)) == {"hv_range": ([1, 3], [2, 4])}
    assert not_carried({"obs_target_speed": True}, {}) == {}


def test_evaluate_reports_a_checkpoints_traffic_counts_it_does_not_run(tmp_path):
    """End to end: a run trained with one CAV and one HV, evaluated without naming the counts,
    warns and records them in eval.json; given them again it scores its own final evaluation."""
    run = train(tmp_path, "counts", "train.episodes=3", SHORT, "+env.overrides.cav_range=[1,1]",
                "+env.overrides.hv_range=[1,1]")
    own = json.loads((run / "eval.json").read_text())
    r = cli("ldpd.evaluate", f"checkpoint={run}", SHORT, "eval.seeds=[0,20]",
            f"hydra.run.dir={tmp_path / 'apart'}", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    said = r.stdout + r.stderr  # Hydra logs to stdout
    assert "WARNING" in said and "env.overrides.cav_range=[1, 1]" in said
    assert "env.overrides.hv_range=None" in said
    apart = json.loads((tmp_path / "apart" / "eval.json").read_text())
    assert apart["trained_on"]["env_overrides_not_applied"] == {"cav_range": [1, 1], "hv_range": [1, 1]}
    r = cli("ldpd.evaluate", f"checkpoint={run}", SHORT, "eval.seeds=[0,20]",
            "+env.overrides.cav_range=[1,1]", "+env.overrides.hv_range=[1,1]",
            f"hydra.run.dir={tmp_path / 'same'}", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    same = json.loads((tmp_path / "same" / "eval.json").read_text())
    assert "env_overrides_not_applied" not in same["trained_on"]
    assert same["reward"] == pytest.approx(own["reward"], abs=1e-9)


def test_evaluate_carries_a_checkpoints_traffic(tmp_path):
    """A run trained with env.traffic=lineage scores its own final evaluation when evaluated
    without naming it (its eval.json says which counts); env.traffic=paper given scores it
    among the paper's counts and says so too."""
    run = train(tmp_path, "lineage", "train.episodes=2", SHORT, "env.traffic=lineage")
    own = json.loads((run / "eval.json").read_text())
    assert (own["traffic"], own["cav_range"], own["hv_range"]) == ("lineage", [1, 3], [1, 3])
    seeds = "eval.seeds=[0,20]"  # the smoke experiment's final evaluation
    same = cli("ldpd.evaluate", f"checkpoint={run}", SHORT, seeds,
               f"hydra.run.dir={tmp_path / 'same'}", cwd=tmp_path)
    assert same.returncode == 0, same.stderr[-3000:]
    got = json.loads((tmp_path / "same" / "eval.json").read_text())
    assert got["traffic"] == got["trained_on"]["traffic"] == "lineage"
    assert got["cav_range"] == [1, 3] and got["reward"] == pytest.approx(own["reward"], abs=1e-9)
    paper = cli("ldpd.evaluate", f"checkpoint={run}", SHORT, seeds, "env.traffic=paper",
                f"hydra.run.dir={tmp_path / 'paper'}", cwd=tmp_path)
    assert paper.returncode == 0, paper.stderr[-3000:]
    other = json.loads((tmp_path / "paper" / "eval.json").read_text())
    assert (other["traffic"], other["cav_range"], other["trained_on"]["traffic"]) == \
        ("paper", [2, 4], "lineage")


def test_evaluate_on_another_density_keeps_counts_given_one_by_one_as_their_traffic(tmp_path):
    """A run from before env.traffic, trained with MARL_CAVs' easy counts given one by one
    (env.overrides.cav_range / hv_range = [1, 3]), evaluated on medium (Tables IV-V) draws the
    lineage's medium counts, 2-4 + 2-4, not the paper's 4-6: its traffic is carried, and the
    easy-only counts are neither applied there nor reported as missing."""
    run = train(tmp_path, "counts13", "train.episodes=2", SHORT, "+env.overrides.cav_range=[1,3]",
                "+env.overrides.hv_range=[1,3]")
    r = cli("ldpd.evaluate", f"checkpoint={run}", SHORT, "eval.seeds=[0,20]", "density=medium",
            f"hydra.run.dir={tmp_path / 'medium'}", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads((tmp_path / "medium" / "eval.json").read_text())
    assert (got["traffic"], got["cav_range"], got["hv_range"]) == ("lineage", [2, 4], [2, 4])
    assert got["trained_on"]["traffic"] == "lineage"
    assert "env_overrides_not_applied" not in got["trained_on"]


def test_wandb_offline_logger(tmp_path):
    run_dir = tmp_path / "wb"
    r = cli("ldpd.run", "experiment=smoke", "train.episodes=3", "logger=wandb", SHORT,
            f"hydra.run.dir={run_dir}", cwd=tmp_path, env_extra={"WANDB_MODE": "offline"})
    assert r.returncode == 0, r.stderr[-3000:]
    runs_ = list((run_dir / "wandb").glob("offline-run-*"))
    assert len(runs_) == 1 and list(runs_[0].glob("*.wandb"))


def test_ldpd_distils_then_stops_calling_the_teacher(tmp_path):
    """The default expert (vectorised: no requests) and its ReAct loop through litellm
    (teacher.engine=react) teach the same: the same decisions, losses and eval.json."""
    runs_ = {}
    for engine in ("auto", "react"):
        d = train(tmp_path, engine, "algo=ldpd", "teaching.episodes=3", "train.episodes=6",
                  f"teacher.engine={engine}", SHORT)
        table = rows(d)
        assert len(table) == 3 and int(table[0]["episode"]) == 0 and int(table[2]["episode"]) >= 6
        during, after = table[1], table[2]
        assert float(during["kl_weight"]) > 0 and float(during["loss_kl_teacher"]) > 0
        assert float(during["teacher/decisions"]) > 0
        # after the teaching phase: lambda is 0, no KL term, and not one more teacher decision
        assert float(after["kl_weight"]) == 0 and after["loss_kl_teacher"] == ""
        assert after["teacher/decisions"] == during["teacher/decisions"]
        assert json.loads((d / "eval.json").read_text())["algo"] == "ldpd"
        runs_[engine] = (d, during)
    (vec, v_during), (react, r_during) = runs_["auto"], runs_["react"]
    assert "teacher/requests" not in v_during and float(r_during["teacher/requests"]) > 0
    assert (vec / "eval.json").read_text() == (react / "eval.json").read_text()
    for key in ("loss_objective", "loss_kl_teacher", "train_reward", "teacher/decisions",
                "teacher/cav_decisions", "teacher/corrections", "teacher/fallbacks"):
        assert v_during[key] == r_during[key], key


def test_lambda_floor_keeps_the_teacher_after_teaching(tmp_path):
    """teaching.lambda_floor=0.5: after the teaching phase lambda stays at 0.5, the KL term
    stays in the loss and the teacher goes on deciding; the students act throughout."""
    d = train(tmp_path, "floor", "algo=ldpd", "teaching.episodes=3", "train.episodes=6",
              "teaching.execute=student", "teaching.lambda_floor=0.5", SHORT)
    during, after = rows(d)[1], rows(d)[2]
    assert int(after["episode"]) >= 6
    assert float(after["kl_weight"]) == 0.5 and float(after["loss_kl_teacher"]) > 0
    assert float(after["teacher/decisions"]) > float(during["teacher/decisions"]) > 0


def test_ldpd_with_an_llm_teacher_over_http(tmp_path, fake_llm):
    """The whole real-LLM path in training: litellm -> HTTP -> a fake OpenAI server on
    127.0.0.1 answering every request with a plain-text decision (and, every 7th, garbage)."""
    calls = {"n": 0}

    def responder(body):
        calls["n"] += 1
        return {"garbage": True} if calls["n"] % 7 == 0 else {"text": "Thought: keep lane.\nFinal Answer: IDLE"}

    fake_llm.responder = responder
    d = train(tmp_path, "llm", "algo=ldpd", "teacher=llm", "teacher.model=openai/fake",
              f"teacher.api_base={fake_llm.api_base}", "teacher.use_tools=false",
              "teacher.timeout_s=5", f"teacher.cache_dir={tmp_path}/cache",
              "teaching.episodes=3", "train.episodes=4", SHORT)
    table = rows(d)
    requests = float(table[1]["teacher/requests"])
    assert requests > 0 and fake_llm.count >= requests
    fallbacks = float(table[1]["teacher/fallbacks"])
    assert 0 < fallbacks < requests  # the garbage answers fell back, the rest were used
    assert (tmp_path / "cache").exists() and any((tmp_path / "cache").rglob("*.json"))


def test_checkpoint_in_the_lineages_episode_on_both_backends(runs):
    """env.remove_exited=false: the CAVs drive on past the road's end until the horizon (the
    lineage's episode), the same on both backends, and named apart from its training's."""
    tmp, dirs = runs
    results = {}
    for backend in ("highway", "batched"):
        out = tmp / f"lineage_end_{backend}"
        r = cli("ldpd.evaluate", f"checkpoint={dirs['maa2c']}", f"env.backend={backend}",
                "env.remove_exited=false", "eval.seeds=[0,20]", "record.enabled=false",
                f"hydra.run.dir={out}", cwd=tmp)
        assert r.returncode == 0, r.stderr[-3000:]
        results[backend] = json.loads((out / "eval.json").read_text())
    h, b = results["highway"], results["batched"]
    assert h["remove_exited"] is b["remove_exited"] is False
    # sampled (the default): a seed's draws depend on its seed and step only, so both agree
    assert h["deterministic"] is b["deterministic"] is False
    # no CAV left: an episode without a crash runs to the horizon
    for out in (tmp / "lineage_end_highway", tmp / "lineage_end_batched"):
        eps = json.loads((out / "eval_episodes.json").read_text())
        assert all(e["steps"] == 100 and not e["all_exited"] for e in eps if not e["collision"])
    assert h["trained_on"]["remove_exited"] is True
    assert h["trained_on"]["method"].endswith(" (evaluated with env.remove_exited=False)")
    assert b["success_rate"] == h["success_rate"] and b["collision_rate"] == h["collision_rate"]
    assert b["reward"] == pytest.approx(h["reward"], rel=1e-12)
    assert b["avg_speed"] == pytest.approx(h["avg_speed"], rel=1e-12)


def test_checkpoint_scores_the_same_on_both_backends(runs):
    """Argmax actions in the episode it was trained in (sampled actions, the default, are
    checked in the lineage's episode just above)."""
    deterministic = "true"
    tmp, dirs = runs
    results = {}
    for backend in ("highway", "batched"):
        out = tmp / f"both_{backend}_{deterministic}"
        r = cli("ldpd.evaluate", f"checkpoint={dirs['mappo']}", f"env.backend={backend}",
                "eval.seeds=[0,20,40,60]", "record.enabled=false", f"hydra.run.dir={out}",
                f"eval.deterministic={deterministic}", cwd=tmp)
        assert r.returncode == 0, r.stderr[-3000:]
        results[backend] = json.loads((out / "eval.json").read_text())
    h, b = results["highway"], results["batched"]
    assert b["backend"] == "batched" and b["episodes"] == h["episodes"] == 4
    assert h["deterministic"] is b["deterministic"] is (deterministic == "true")
    # among the HVs it was trained with (env.speed_limit=20), not today's default 30, and with
    # its episode's end (vehicles leave at the road's end), not today's lineage end
    assert h["trained_on"]["speed_limit"] == b["trained_on"]["speed_limit"] == 20.0
    assert h["trained_on"]["remove_exited"] is h["remove_exited"] is b["remove_exited"] is True
    # both from the envs' float64 arrays (episode_end): equal but for summation order
    assert b["success_rate"] == h["success_rate"] and b["collision_rate"] == h["collision_rate"]
    assert b["reward"] == pytest.approx(h["reward"], rel=1e-12)
    assert b["avg_speed"] == pytest.approx(h["avg_speed"], rel=1e-12)


# ---------------------------------------------------------------------------- pinned numbers
# tests/data/pinned/<run>/: eval.json and metrics.csv of smoke runs made with the code before
# the structural refactor (issue 10), each with its command.txt. The same seed must keep giving
# the same numbers; only timings and the diagnostics whose definition changed are not compared.
PINNED = Path(__file__).parent / "data" / "pinned"
NOT_PINNED = {"sps", "approx_kl", "clipfrac", "explained_variance"}


def _same_figure(got, want) -> bool:
    """Equal, or for real numbers equal to 0.5% relative: the same seed gives the same run
    bit for bit on one machine, but another CPU's kernels (AVX2 against AVX-512) round the
    losses differently in the 7th digit, and LDPD's 16 steps a batch carry it to the 3rd (on
    an AMD EPYC VM: 9 figures differ, by 1e-6 to 1.5e-3, none of them an evaluation)."""
    if got == want:
        return True
    try:
        g, w = float(got), float(want)
    except (TypeError, ValueError):
        return False
    if isinstance(want, int) or (isinstance(want, str) and want.lstrip("-").isdigit()):
        return False  # counts (episodes, frames, decisions) are exact everywhere
    return g == pytest.approx(w, rel=5e-3, abs=1e-6) or (math.isnan(g) and math.isnan(w))


def assert_matches_pinned(run_dir: Path, name: str) -> None:
    ref = PINNED / name
    got_eval = json.loads((run_dir / "eval.json").read_text())
    for key, value in json.loads((ref / "eval.json").read_text()).items():  # new keys may exist
        assert _same_figure(got_eval[key], value), (name, key, got_eval[key], value)
    with (ref / "metrics.csv").open() as f:
        want = list(csv.DictReader(f))
    got = rows(run_dir)
    assert len(got) == len(want)
    for g, w in zip(got, want):
        for key, value in w.items():
            if key in NOT_PINNED or key.endswith("_s"):
                continue
            if key not in g and key.startswith("teacher/"):  # the vectorised expert makes no
                continue  # LLM requests: the request layer's counters are not written
            assert _same_figure(g[key], value), (name, w["episode"], key, g[key], value)
    files = sorted(p.name for p in (run_dir / "mcap").iterdir())
    assert files == (ref / "mcap_files.txt").read_text().split()


@pytest.mark.parametrize("algo", ["maa2c", "mappo", "maacktr"])
def test_highway_smoke_runs_match_pinned(runs, algo):
    _, dirs = runs
    assert_matches_pinned(dirs[algo], f"{algo}_highway")


def test_ldpd_batched_smoke_run_matches_pinned(tmp_path):
    args = (PINNED / "ldpd_batched2_s2m" / "command.txt").read_text().split()[4:]
    assert args[0] == "algo=ldpd"
    # pinned when evaluations ran on highway-env (batched evaluation agrees to ~1e-16: below)
    # and one update per batch (the default again since the schedule study)
    assert_matches_pinned(train(tmp_path, "ldpd", *args, "eval.backend=highway",
                                "train.update_schedule=batch", *OLD_DEFAULTS),
                          "ldpd_batched2_s2m")


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="this machine has a GPU")
def test_device_cuda_without_a_gpu_fails_clearly(tmp_path):
    r = cli("ldpd.run", "experiment=smoke", "device=cuda", f"hydra.run.dir={tmp_path}/bad",
            cwd=tmp_path)
    assert r.returncode == 2 and "device='cuda'" in r.stderr and "no GPU" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "bad" / "metrics.csv").exists()


def test_an_old_config_is_read_as_it_ran():
    """ldpd.legacy: keys an old config lacks are what it ran with (the report's labels and
    resume='s same-run check read them), and present keys are as written."""
    from ldpd.legacy import run_values

    old = {"env": {"num_envs": 1, "overrides": {"speed_limit": 25}}, "eval": {}, "train": {}}
    v = run_values(old)
    assert v["train.update_schedule"] == "episode"  # one env: one update per episode
    assert v["eval.deterministic"] is True  # argmax before the sampled default
    assert v["env.speed_limit"] == 25.0 and v["env.remove_exited"] is True
    assert run_values({"env": {"num_envs": 8}})["train.update_schedule"] == "batch"
    new = {"env": {"num_envs": 1, "speed_limit": 30.0, "remove_exited": False},
           "eval": {"deterministic": False}, "train": {"update_schedule": "batch"}}
    assert {k: run_values(new)[k] for k in ("train.update_schedule", "eval.deterministic",
                                            "env.speed_limit", "env.remove_exited")} == \
        {"train.update_schedule": "batch", "eval.deterministic": False,
         "env.speed_limit": 30.0, "env.remove_exited": False}

"""python -m ldpd.reproduce: what the tables need is run once, then the report."""

import subprocess
import sys

import pytest

from ldpd.reproduce import ReproduceError, parse, plan


def test_the_plan_of_all_tables():
    o = parse(["budget=quarter", "out=/tmp/r"])
    steps = plan(o)
    train = [s for s in steps if s[0].startswith("train")]
    drivers = [s for s in steps if s[0].startswith("driver")]
    assert len(train) == 1 and len(drivers) == 12  # one sweep; expert and DiLu in 2 x 3 cells
    cmd = train[0][1]
    assert "hydra/launcher=population" in cmd and "algo=maa2c,mappo,maacktr,ldpd" in cmd
    assert "scenario=1,2" in cmd and "density=easy,medium,hard" in cmd
    assert "seed=0,2000,2021" in cmd and "train.episodes=5000" in cmd
    llm = plan(parse(["tables=1", "llm_models=openai/gpt-4o", "scenarios=1", "densities=easy"]))
    assert any("teacher.model=openai/gpt-4o" in s[1] for s in llm)
    for bad, words in (("tables=6", "tables=6"), ("budget=huge", "paper, quarter, smoke"),
                       ("density=easy", "densities")):
        with pytest.raises(ReproduceError, match=words):
            parse([bad])


def test_ldpd_overrides_train_ldpd_in_a_sweep_of_its_own_and_add_its_teacher():
    own = "teaching.execute=student teacher.expert.cruise_speed=30 teacher.expert.time_gap=0.6"
    steps = plan(parse(["budget=quarter", "out=/tmp/r", "tables=2,3", f"ldpd_overrides={own}"]))
    train = [s for s in steps if s[0].startswith("train")]
    assert len(train) == 2  # the baselines, then LDPD with its settings, one sweep each
    assert "algo=maa2c,mappo,maacktr" in train[0][1] and "teaching.execute=student" not in train[0][1]
    assert "algo=ldpd" in train[1][1] and "hydra.sweep.dir=/tmp/r/train_ldpd" in train[1][1]
    assert {"teaching.execute=student", "teacher.expert.time_gap=0.6"} <= set(train[1][1])
    taught = [s for s in steps if s[0].startswith("driver expert_taught")]
    assert len(taught) == 6  # Table III's teacher: the expert with the LDPD runs' teacher keys
    assert "teacher.expert.cruise_speed=30" in taught[0][1]
    assert "teaching.execute=student" not in taught[0][1]
    for bad, words in (("teaching.execute=nobody", "expected one of \\[teacher, student\\]"),
                       ("teaching.nokey=1", "teaching.nokey"),
                       ("student", "'student' is not a KEY=VALUE"),
                       ("hydra.run.dir=x", "hydra.run.dir=x")):
        with pytest.raises(ReproduceError, match=words):
            parse([f"ldpd_overrides={bad}"])
    with pytest.raises(ReproduceError, match="no LDPD run to apply them to"):
        parse(["methods=maa2c", "tables=2", "ldpd_overrides=teaching.execute=student"])


def test_smoke_reproduction_runs_skips_and_reports(tmp_path):
    out = tmp_path / "repro"
    cmd = [sys.executable, "-m", "ldpd.reproduce", "budget=smoke", "tables=2,3", "scenarios=1",
           "densities=easy", "seeds=0", "methods=ldpd", "num_envs=2", f"out={out}",
           "ldpd_overrides=teacher.expert.time_gap=0.6"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    report = (out / "REPORT.md").read_text()
    # the smoke budget's teaching length, env count and the LDPD overrides name the row, which
    # carries the paper's number (no all-missing paper row beside it; on medium, with no run,
    # the paper's row stands alone); the overrides' teacher has a Table III row of its own
    assert "| easy | ldpd[teaching.episodes=3,env.num_envs=2,teacher.expert.time_gap=0.6] | " in report
    assert "| 1 | Teacher (driver=expert[teacher.expert.time_gap=0.6]) | 100% (n=1) / 98% |" in report
    table2 = report.split("## Table II")[1].split("## Table III")[0]
    assert "(n=1) / 80.44" in table2 and "| easy | Ours (ldpd) |" not in table2
    assert "| medium | Ours (ldpd) | missing / 56.91" in table2
    assert "| 1 | Teacher (driver=expert) | " in report and "missing / 82%" in report
    assert (out / "fig4_reward.png").exists() and (out / "commands.txt").exists()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.count("done before") == 3  # training, the two experts

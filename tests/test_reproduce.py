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


def test_smoke_reproduction_runs_skips_and_reports(tmp_path):
    out = tmp_path / "repro"
    cmd = [sys.executable, "-m", "ldpd.reproduce", "budget=smoke", "tables=2,3", "scenarios=1",
           "densities=easy", "seeds=0", "methods=ldpd", "num_envs=2", f"out={out}"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    report = (out / "REPORT.md").read_text()
    # the smoke budget's teaching length and env count name the row; the paper's row is missing
    assert "| easy | ldpd[teaching.episodes=3,env.num_envs=2] | " in report
    assert "(n=1) / 80.44" in report and "| easy | Ours (ldpd) | missing / 80.44" in report
    assert "| 1 | Teacher (driver=expert) | " in report and "missing / 82%" in report
    assert (out / "fig4_reward.png").exists() and (out / "commands.txt").exists()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.count("done before") == 2  # training, the driver

"""Issue 11's misbehaving endpoint end to end (experiments/faulty_server_smoke.py, shortened): a
real ``python -m ldpd.run algo=ldpd teacher=llm`` process against the fake server where 1 answer
in 9 stalls 20 s and the others are HTTP 500, garbage, an action or a tool that does not exist,
JSON or a proper answer. Every fault is counted in metrics.csv under its own name."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_script():
    spec = importlib.util.spec_from_file_location("faulty_server_smoke", ROOT / "experiments" / "faulty_server_smoke.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_fault_of_the_misbehaving_server_is_counted(tmp_path):
    smoke = load_script()
    res = smoke.run(tmp_path / "run", 1.0,
                    ["teacher.straggler_factor=4", "teacher.retry_backoff_s=0.05", "+env.overrides.duration=6",
                     "teaching.episodes=1", "train.episodes=2", "train.eval_every=2"], timeout_s=300)
    assert res["returncode"] == 0, res["stderr"][-3000:]
    c = res["counters"]
    # the stalls were cut (as stragglers, before the 1 s deadline) and their HTTP requests aborted
    assert c["teacher/deadlines"] >= 1 and c["teacher/fallback/deadline"] == c["teacher/deadlines"]
    assert 1 <= c["teacher/stragglers"] <= c["teacher/deadlines"] and res["aborted"] >= 1
    assert c["teacher/retries/http_500"] >= 1  # HTTP 500: retried, counted by cause
    assert c["teacher/fallback/bad_response"] >= 1  # garbage
    assert c["teacher/fallback/unavailable_action"] >= 1  # "Final Answer: fly away"
    assert c["teacher/planner/tool_errors"] >= 1  # the tool "teleport"
    assert c["teacher/planner/parse/json"] >= 1 and c["teacher/planner/parse/final_answer"] >= 1
    # each fallback has one category, and they add up
    cats = sum(v for k, v in c.items() if k.startswith("teacher/fallback/"))
    assert cats == c["teacher/fallbacks"]
    # a stall is 1 server hit in 9 (retries are hits too): the cuts are about those, not every
    # request (a loaded machine may cut a few slow answers as well)
    assert c["teacher/deadlines"] <= 2 * (res["served"] // 9 + 1)

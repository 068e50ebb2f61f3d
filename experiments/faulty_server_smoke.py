"""Issue 11's misbehaving endpoint, reproduced: ``algo=ldpd teacher=llm experiment=smoke`` against
an OpenAI-compatible server on 127.0.0.1 where 1 answer in 9 stalls 20 s and the others are HTTP
500, garbage, an action that does not exist, a tool that does not exist, JSON, or a proper answer.

    .venv/bin/python experiments/faulty_server_smoke.py [--round-timeout-s 1] [--out DIR] [ldpd.run overrides...]

Prints the wall time of the run and every non-zero ``teacher/`` counter of the last metrics.csv
row (requests, fallbacks by category, deadlines, ...). Exits non-zero if the run fails. The
server is tests/fake_llm.py (stdlib only); the run is a real ``python -m ldpd.run`` process
talking HTTP through litellm.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from fake_llm import FakeLLMServer  # noqa: E402

# The mix, in this order, the 9th of every 9 answers stalling.
KINDS = [{"status": 500}, {"garbage": True}, {"text": "Final Answer: fly away"}, "tool",
         {"text": '{"action": "IDLE"}'}, {"text": "Final Answer: SLOWER"},
         {"text": "Thought: ok.\nFinal Answer: IDLE"}, {"status": 500}]
STALL_S = 20.0


def responder():
    n = itertools.count()
    lock = threading.Lock()

    def answer(body: dict) -> dict:
        with lock:
            k = next(n)
        if k % 9 == 8:
            return {"stall": STALL_S}
        b = KINDS[k % 9]
        if b == "tool":
            return {"tool_calls": [{"name": "teleport", "arguments": {"vehicle_id": 0}}]}
        return b

    return answer


def run(out: Path, round_timeout_s: float | None, extra: list[str], timeout_s: float = 900) -> dict:
    """One smoke run against the faulty server; returns wall time, exit code and counters."""
    with FakeLLMServer(responder=responder()) as srv:
        args = [sys.executable, "-m", "ldpd.run", "algo=ldpd", "teacher=llm", "experiment=smoke",
                "teacher.model=openai/fake", f"teacher.api_base={srv.api_base}",
                "teacher.supports_tools=true", "teacher.cache_mode=off",
                f"teacher.round_timeout_s={'null' if round_timeout_s is None else round_timeout_s}",
                "record.enabled=false", f"hydra.run.dir={out}", *extra]
        env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled",
               "LITELLM_LOCAL_MODEL_COST_MAP": "True"}  # openai/ + api_base: a dummy key is sent
        t0 = time.perf_counter()
        r = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout_s)
        wall = time.perf_counter() - t0
        served, aborted = srv.count, srv.aborted
    result = {"wall_s": wall, "returncode": r.returncode, "stderr": r.stderr, "served": served,
              "aborted": aborted, "counters": {}}
    metrics = out / "metrics.csv"
    if r.returncode == 0 and metrics.exists():
        with metrics.open() as f:
            last = list(csv.DictReader(f))[-1]
        result["counters"] = {k: float(v) for k, v in last.items()
                              if k.startswith("teacher/") and v not in ("", None) and float(v) != 0}
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--round-timeout-s", type=float, default=1.0,
                   help="teacher.round_timeout_s (<= 0: no deadline)")
    p.add_argument("--out", type=Path, default=None, help="run directory (default: a temporary one)")
    args, extra = p.parse_known_args(argv)
    rt = args.round_timeout_s if args.round_timeout_s > 0 else None
    out = args.out or Path(tempfile.mkdtemp(prefix="ldpd_faulty_")) / "run"
    res = run(out, rt, extra)
    print(f"algo=ldpd teacher=llm experiment=smoke, teacher.round_timeout_s={rt}: "
          f"exit {res['returncode']}, wall {res['wall_s']:.1f} s, server answered/handled "
          f"{res['served']} requests, {res['aborted']} stalled ones cancelled by the client")
    for k, v in sorted(res["counters"].items()):
        print(f"  {k:40s} {v:g}")
    if res["returncode"] != 0:
        print(res["stderr"][-3000:], file=sys.stderr)
    print(f"run directory: {out}")
    return res["returncode"]


if __name__ == "__main__":
    sys.exit(main())

"""Drive every CAV with the teacher (expert planner model + Safety Checker) through the real MergeEnv.

    LITELLM_LOCAL_MODEL_COST_MAP=True OMP_NUM_THREADS=1 PYTHONPATH=src \
        .venv/bin/python experiments/expert_driver.py --seeds 20 --scenarios 1 2 --densities easy medium

Prints, per scenario and density: success rate, collision rate, mean CAV speed, wall seconds and
LLM requests (calls through the client) per episode, fallbacks and Safety Checker corrections per
episode. ``--direct`` skips litellm and calls the expert rule on the tools directly (same actions,
no LLM plumbing) to separate the cost of the rule from that of the request layer.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from ldpd.envs.merge import MergeEnv  # noqa: E402


def run_episode(env: MergeEnv, seed: int, teacher, direct: bool = False, checker=None) -> dict:
    from ldpd.teacher.expert import expert_action
    from ldpd.teacher.tools import ToolContext

    env.reset(seed=seed)
    done = False
    info: dict = {}
    t0 = time.perf_counter()
    req0 = teacher.client.stats.calls if teacher is not None else 0
    fb0 = teacher.counters["fallbacks"] if teacher is not None else 0
    cor0 = teacher.counters["corrections"] if teacher is not None else 0
    corrections = 0
    while not done:
        scene = env.scene()
        if direct:
            a = np.full(env.n_slots, 1, dtype=np.int64)
            ctx = ToolContext(scene)
            for slot, row in enumerate(scene.agent_vehicle):
                if row >= 0:
                    a[slot], _ = expert_action(scene, int(scene.vid[row]), ctx=ctx)
            if checker is not None:
                res = checker.check(scene, a.copy())
                new = np.asarray(res.actions, dtype=np.int64)
                corrections += int(((new != a) & (scene.agent_vehicle >= 0)).sum())
                a = new
        else:
            d = teacher.decide(scene)
            a = np.where(d.valid, d.action, 1).astype(np.int64)
        _, _, term, trunc, info = env.step(a)
        done = term or trunc
    ep = info["episode"]
    out = {
        "seed": seed,
        "success": bool(ep["success"]),
        "collision": bool(ep["collision"]),
        "avg_speed": float(ep["avg_speed"]),
        "steps": int(ep["steps"]),
        "n_cav": int(ep["n_cav"]),
        "n_hv": int(ep["n_hv"]),
        "wall_s": time.perf_counter() - t0,
        "requests": (teacher.client.stats.calls - req0) if teacher is not None else 0,
        "fallbacks": (teacher.counters["fallbacks"] - fb0) if teacher is not None else 0,
        "corrections": (teacher.counters["corrections"] - cor0) if teacher is not None else corrections,
    }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="episodes per cell (seeds start..start+n-1)")
    ap.add_argument("--seed-start", type=int, default=0)
    ap.add_argument("--eval-seeds", action="store_true",
                    help="the lineage's fixed evaluation seeds 0, 20, ..., 580 (30 episodes; overrides --seeds)")
    ap.add_argument("--scenarios", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--densities", nargs="+", default=["easy", "medium"])
    ap.add_argument("--no-safety", action="store_true", help="planner only (no Safety Checker)")
    ap.add_argument("--direct", action="store_true", help="call the expert rule directly (no litellm)")
    ap.add_argument("--use-tools", default="auto", choices=["auto", "true", "false"])
    ap.add_argument("--json", help="write per-episode results to this file")
    ap.add_argument("--verbose", action="store_true", help="one line per episode")
    args = ap.parse_args(argv)

    from ldpd.teacher.teacher import Teacher

    use_tools = {"auto": "auto", "true": True, "false": False}[args.use_tools]
    rows = []
    print(f"{'scen':>4} {'density':>7} {'n':>3} {'success':>8} {'collide':>8} {'speed':>6} {'s/ep':>6} "
          f"{'req/ep':>7} {'fb/ep':>6} {'corr/ep':>7}")
    for sc in args.scenarios:
        for dens in args.densities:
            env = MergeEnv(config={"scenario": sc, "density": dens})
            teacher = None
            checker = None
            if args.direct:
                if not args.no_safety:
                    from ldpd.teacher.safety_checker import SafetyChecker

                    checker = SafetyChecker(n_step=5, seed=0)  # as Teacher (safety.seed = 0)
            else:
                teacher = Teacher({"model": "ldpd_expert/v1", "use_tools": use_tools},
                                  safety={"teacher": not args.no_safety})
            cell = []
            seeds = range(0, 600, 20) if args.eval_seeds else range(args.seed_start, args.seed_start + args.seeds)
            for s in seeds:
                r = run_episode(env, s, teacher, direct=args.direct, checker=checker)
                r.update(scenario=sc, density=dens)
                cell.append(r)
                if args.verbose:
                    print("   ", json.dumps(r))
                    sys.stdout.flush()
            rows += cell
            n = len(cell)
            print(f"{sc:>4} {dens:>7} {n:>3} {np.mean([r['success'] for r in cell]):>8.2f} "
                  f"{np.mean([r['collision'] for r in cell]):>8.2f} {np.mean([r['avg_speed'] for r in cell]):>6.1f} "
                  f"{np.mean([r['wall_s'] for r in cell]):>6.2f} {np.mean([r['requests'] for r in cell]):>7.0f} "
                  f"{np.mean([r['fallbacks'] for r in cell]):>6.2f} {np.mean([r['corrections'] for r in cell]):>7.2f}")
            sys.stdout.flush()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

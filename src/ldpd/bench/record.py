"""Measure the recorder's cost: ``python -m ldpd.bench.record [--cav 8 --hv 8 --steps 100 ...]``.

Synthetic frames in the env's format (docs/record.md), nothing of the simulator. Prints the
microseconds per logged step (wall and CPU: log_step only; ``us_per_step_all`` includes
start/end_episode, the per-episode flush and the file finish), bytes per step on disk, and the
MB that a 20 000-episode run recording every 100th training episode writes for those 200.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from ldpd.record.recorder import RunRecorder


def synthetic_road() -> dict:
    xs = np.linspace(0.0, 520.0, 105)
    lanes = [{"id": f"{a}-{b}-{i}", "points": [[float(x), 4.0 * i] for x in xs if x0 <= x <= x1],
              "width": 4.0, "kind": "straight", "forbidden": False}
             for i in range(2) for a, b, x0, x1 in (("a", "b", 0, 320), ("b", "c", 320, 420),
                                                    ("c", "d", 420, 520))]
    ramp = np.linspace(0.0, 320.0, 65)
    lanes.append({"id": "j-k-0", "points": [[float(x), 14.5 - 3.25 * (1 - np.cos(
        np.pi * max(0.0, x - 220) / 100)) if x > 220 else 14.5] for x in ramp],
        "width": 4.0, "kind": "sine", "forbidden": True})
    lanes.append({"id": "b-c-2", "points": [[320.0, 8.0], [420.0, 8.0]], "width": 4.0,
                  "kind": "straight", "forbidden": True})
    return {"lanes": lanes, "length": 520.0}


def synthetic_frames(n_cav: int = 8, n_hv: int = 8, steps: int = 100, agents: int | None = None,
                     k: int = 6, f: int = 7, teacher: bool = True, seed: int = 0):
    """Yield ``steps`` frames: vehicles driving along +x, agents = the CAVs (padded to A)."""
    rng = np.random.default_rng(seed)
    n = n_cav + n_hv
    a_slots = agents or n_cav
    ids = np.arange(n, dtype=np.int64) + 100
    kind = np.array([0] * n_cav + [1] * n_hv, dtype=np.int8)
    x = np.sort(rng.uniform(0, 220, n))[::-1].copy()
    y = np.where(np.arange(n) % 3 == 0, 14.5, 4.0 * (np.arange(n) % 2)).astype(float)
    v = rng.uniform(22, 28, n)
    lanes = ["j-k-0" if yy > 10 else f"a-b-{int(yy // 4)}" for yy in y]
    for s in range(steps):
        x = x + v * 0.2
        heading = 0.02 * np.sin(0.1 * s + np.arange(n))
        crashed = np.zeros(n, bool)
        vid = np.full(a_slots, -1, np.int64)
        vid[:n_cav] = ids[:n_cav]
        frame = {
            "step": s, "t": round(0.2 * s, 6),
            "vehicles": {"id": ids, "kind": kind, "x": x.copy(), "y": y.copy(),
                         "heading": heading, "speed": v.copy(), "length": np.full(n, 5.0),
                         "width": np.full(n, 2.0), "lane": list(lanes),
                         "alive": np.ones(n, bool), "crashed": crashed},
            "agents": {"vehicle_id": vid,
                       "observation": rng.standard_normal((a_slots, k, f)).astype(np.float32),
                       "action_mask": rng.random((a_slots, 5)) < 0.8,
                       "action": rng.integers(0, 5, a_slots),
                       "reward": rng.standard_normal(a_slots),
                       "alive": vid >= 0},
        }
        if teacher:
            frame["teacher"] = {"action": rng.integers(0, 5, a_slots),
                                "corrected": rng.random(a_slots) < 0.1,
                                "reasoning": [f"agent {i}: keep a safe gap, merge later"
                                              for i in range(a_slots)]}
        yield frame


def measure(n_cav=8, n_hv=8, steps=100, episodes=5, teacher=True, compression="zstd",
            scene=True, out: str | None = None) -> dict:
    frames = list(synthetic_frames(n_cav, n_hv, steps, teacher=teacher))
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(out or tmp)
        rec = RunRecorder(run, compression=compression, scene=scene)
        rec.start_run({"bench": True}, synthetic_road())
        step_time = cpu_time = 0.0
        t_all = time.perf_counter()
        for ep in range(episodes):
            rec.start_episode(ep, {"seed": ep, "phase": "eval"})
            t0, c0 = time.perf_counter(), time.process_time()
            for fr in frames:
                rec.log_step(fr)
            step_time += time.perf_counter() - t0
            cpu_time += time.process_time() - c0
            rec.end_episode({"success": True, "collision": False, "reward": 1.0,
                             "steps": steps})
        rec.close()
        t_all = time.perf_counter() - t_all
        size = sum(p.stat().st_size for p in rec.files)
    n = steps * episodes
    per_ep = size / episodes
    return {"vehicles": n_cav + n_hv, "agents": n_cav, "teacher": teacher, "scene": scene,
            "compression": compression, "us_per_step": 1e6 * step_time / n,
            "cpu_us_per_step": 1e6 * cpu_time / n,
            "us_per_step_all": 1e6 * t_all / n, "bytes_per_step": size / n,
            "bytes_per_episode": per_ep,
            # 20 000 training episodes recorded every 100th: 200 episodes (+ every eval episode)
            "MB_per_episode": per_ep / 1e6, "train_MB_N100": per_ep * 200 / 1e6}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m ldpd.bench.record", description=__doc__)
    p.add_argument("--cav", type=int, default=8)
    p.add_argument("--hv", type=int, default=8)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--no-teacher", action="store_true")
    p.add_argument("--no-scene", action="store_true")
    p.add_argument("--compression", default="zstd", choices=["zstd", "lz4", "none"])
    a = p.parse_args(argv)
    r = measure(a.cav, a.hv, a.steps, a.episodes, not a.no_teacher,
                None if a.compression == "none" else a.compression, not a.no_scene)
    print(json.dumps(r, indent=1))


if __name__ == "__main__":
    main()

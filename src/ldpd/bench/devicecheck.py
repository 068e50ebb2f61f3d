"""The prepared GPU check of the batched backend (``make device-check``; a few minutes).

    python -m ldpd.bench.devicecheck [--device cuda] [--sizes 1024,8192,32768] [--steps 40]
                                   [--out device_check.json]

1. Equality: the same episodes stepped by the torch arrays on ``--device`` and by numpy on the
   CPU (the CPU default), B=64, scenario 2 hard, ``terminate_on=never``, random valid actions
   from the same stream: max |dx|, |dv| over all vehicles and steps, and whether the crash and
   lane flags, observations, masks, rewards and done flags agree at every step.
2. Speed: decision steps/s (all envs) of the torch arrays on ``--device`` at each size, next to
   numpy on the CPU at B=1024 and the highway backend, measured in the same run.
3. Training: a short MAA2C run (``ldpd.run`` settings, batched backend, ``--train-envs`` envs,
   ``--train-episodes`` episodes) with ``device=cpu`` and ``device=--device``: frames/s of the
   last training stretch of each (collect + update; evaluation excluded), in the same run.

Prints a table and writes the figures as JSON. ``--device cpu`` runs the same code on the CPU
(what the tests do, at small sizes).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import tempfile
import time

import numpy as np
import torch

from ldpd.config import compose_config
from ldpd.sim import xp as X
from ldpd.sim.batched import BatchedMergeEnv
from ldpd.trainer import Trainer

from .batched import batched_steps_per_s, random_valid
from .env import gym_steps_per_s

CFG = {"scenario": 2, "density": "hard", "terminate_on": "never"}


def equality(device: str, num_envs: int = 64, steps: int = 30, seed: int = 0) -> dict:
    """numpy-on-CPU vs torch-on-device, the same episodes and actions."""
    a = BatchedMergeEnv(CFG, num_envs=num_envs, seed=seed, array_backend="numpy")
    b = BatchedMergeEnv(CFG, num_envs=num_envs, seed=seed, device=device, array_backend="torch",
                        dtype=torch.float64)
    rng = np.random.default_rng(seed)
    out = {"device": device, "num_envs": num_envs, "steps": steps, "max_dx": 0.0, "max_dv": 0.0,
           "flags_equal": True, "obs_mask_reward_equal": True, "done_equal": True}
    for _ in range(steps):
        act = random_valid(rng, np.asarray(a.action_masks()))
        ra = a.step_arrays(act)
        rb = b.step_arrays(torch.as_tensor(act, device=b.st.x.device))
        sa, sb = a.st, b.st.numpy()
        pres = sa.present
        out["max_dx"] = max(out["max_dx"], float(np.abs(sa.x - sb.x)[pres].max(initial=0)))
        out["max_dv"] = max(out["max_dv"], float(np.abs(sa.speed - sb.speed)[pres].max(initial=0)))
        out["flags_equal"] &= bool((sa.crashed == sb.crashed).all() and (sa.lane == sb.lane).all()
                                   and (sa.present == sb.present).all())
        out["obs_mask_reward_equal"] &= bool(
            np.allclose(a.observation(), X.to_numpy(b.observation()), atol=1e-6)
            and (np.asarray(a.action_masks()) == X.to_numpy(b.action_masks())).all()
            and np.allclose(ra["rewards"], X.to_numpy(rb["rewards"]), atol=1e-9))
        out["done_equal"] &= bool((ra["done"] == X.to_numpy(rb["done"])).all())
    out["equal"] = bool(out["flags_equal"] and out["obs_mask_reward_equal"] and out["done_equal"]
                        and out["max_dx"] < 1e-6 and out["max_dv"] < 1e-6)
    return out


def speed(device: str, sizes, steps: int) -> list[dict]:
    torch.set_num_threads(1)
    ref = gym_steps_per_s(CFG, 200)
    rows = [{"path": "highway backend (MergeEnv, one process)", "decisions_per_s": ref}]
    cpu = batched_steps_per_s(CFG, 1024, steps, array_backend="numpy")
    rows.append({"path": "batched B=1024, numpy on the CPU", "decisions_per_s": cpu})
    for B in sizes:
        sps = batched_steps_per_s(CFG, B, steps, array_backend="torch", device=device)
        rows.append({"path": f"batched B={B}, torch on {device}", "decisions_per_s": sps})
    for r in rows:
        r["x_highway"] = r["decisions_per_s"] / ref
    return rows


def training(device: str, num_envs: int, episodes: int) -> list[dict]:
    """Frames/s of the same short MAA2C run on the CPU and on ``device``."""
    rows = []
    for dev in dict.fromkeys(["cpu", device]):
        with tempfile.TemporaryDirectory() as tmp:
            cfg = compose_config(["experiment=smoke", "algo=maa2c", "env.backend=batched",
                                  f"env.num_envs={num_envs}", f"train.episodes={episodes}",
                                  "train.steps_per_batch=100", f"train.eval_every={episodes}",
                                  "eval.seeds=[0]", "record.enabled=false",
                                  "train.progress=none", f"device={dev}"])
            t0 = time.perf_counter()
            Trainer(cfg, tmp).train()
            wall = time.perf_counter() - t0
            with open(os.path.join(tmp, "metrics.csv")) as f:
                last = list(csv.DictReader(f))[-1]
        rows.append({"device": dev, "num_envs": num_envs, "episodes": int(last["episode"]),
                     "frames": int(last["frames"]), "frames_per_s": float(last["sps"]),
                     "wall_s": wall})
    return rows


def population(device: str, ks: list[int], episodes: int) -> list[dict]:
    """Frames/s of populations of K runs (``ldpd.bench.population``): on the CPU for K <= 12
    (the baseline, first row), then on ``device``."""
    from ldpd.bench.population import population_wall

    rows = []
    plan = [("cpu", k) for k in ks if k <= 12]
    if device != "cpu":
        plan += [(device, k) for k in ks]
    for dev, k in plan:
        wall, frames = population_wall(k, episodes, dev)
        rows.append({"device": dev, "k": k, "frames_per_s": frames / wall, "wall_s": wall})
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="ldpd.bench.devicecheck")
    p.add_argument("--device", default="cuda")
    p.add_argument("--sizes", default="1024,8192,32768")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--train-envs", type=int, default=64)
    p.add_argument("--train-episodes", type=int, default=256)
    p.add_argument("--population-k", default="1,12,72",
                   help="population sizes to time on the device (the CPU gets those <= 12)")
    p.add_argument("--population-episodes", type=int, default=16)
    p.add_argument("--out", default="device_check.json")
    args = p.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("ldpd.bench.devicecheck: error: --device cuda but torch sees no GPU "
                         "(use --device cpu to run the same code on the CPU)")
    try:
        sizes = [int(s) for s in args.sizes.split(",") if s]
    except ValueError:
        raise SystemExit(f"ldpd.bench.devicecheck: error: --sizes={args.sizes!r}: expected "
                         "comma-separated integers") from None
    t0 = time.perf_counter()
    name = torch.cuda.get_device_name(0) if args.device.startswith("cuda") else "cpu"
    print(f"== ldpd batched backend on {args.device} ({name}) ==")
    eq = equality(args.device)
    print(f"equality, torch on {args.device} vs numpy on the CPU, B={eq['num_envs']}, "
          f"{eq['steps']} steps: {'EQUAL' if eq['equal'] else 'DIFFERENT'} (max dx "
          f"{eq['max_dx']:.1e} m, max dv {eq['max_dv']:.1e} m/s, flags {eq['flags_equal']}, "
          f"obs/mask/reward {eq['obs_mask_reward_equal']}, done {eq['done_equal']})")
    rows = speed(args.device, sizes, args.steps)
    print(f"{'path':<48}{'decisions/s':>14}{'x highway':>11}")
    for r in rows:
        print(f"{r['path']:<48}{r['decisions_per_s']:>14.1f}{r['x_highway']:>11.1f}")
    train = training(args.device, args.train_envs, args.train_episodes)
    print(f"{'training (MAA2C, batched, ' + str(args.train_envs) + ' envs)':<48}{'frames/s':>14}"
          f"{'x cpu':>11}")
    for r in train:
        print(f"{'device=' + r['device']:<48}{r['frames_per_s']:>14.1f}"
              f"{r['frames_per_s'] / train[0]['frames_per_s']:>11.2f}")
    pop = population(args.device, [int(k) for k in args.population_k.split(",") if k],
                     args.population_episodes)
    print(f"{'population (MAA2C, paper settings, 8 envs per run)':<48}{'frames/s':>14}"
          f"{'x K=1 cpu':>11}")
    for r in pop:
        print(f"{'K=' + str(r['k']) + ', device=' + r['device']:<48}{r['frames_per_s']:>14.1f}"
              f"{r['frames_per_s'] / pop[0]['frames_per_s']:>11.2f}")
    res = {"device": args.device, "device_name": name, "equality": eq, "speed": rows,
           "training": train, "population": pop, "wall_s": time.perf_counter() - t0}
    with open(args.out, "w") as f:
        json.dump(res, f, indent=2)
    print(f"written {args.out} ({res['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()

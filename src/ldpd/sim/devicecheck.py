"""The prepared GPU check of the batched backend (``make device-check``; a few minutes).

    python -m ldpd.sim.devicecheck [--device cuda] [--sizes 1024,8192,32768] [--steps 40]
                                   [--out device_check.json]

1. Equality: the same episodes stepped by the torch arrays on ``--device`` and by numpy on the
   CPU (the CPU default), B=64, scenario 2 hard, ``terminate_on=never``, random valid actions
   from the same stream: max |dx|, |dv| over all vehicles and steps, and whether the crash and
   lane flags, observations, masks, rewards and done flags agree at every step.
2. Speed: decision steps/s (all envs) of the torch arrays on ``--device`` at each size, next to
   numpy on the CPU at B=1024 and the highway backend, measured in the same run.

Prints a table and writes the figures as JSON. ``--device cpu`` runs the same code on the CPU
(what the tests do, at small sizes).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

CFG = {"scenario": 2, "density": "hard", "terminate_on": "never"}


def _actions(rng, mask: np.ndarray) -> np.ndarray:
    g = rng.gumbel(size=mask.shape)
    return np.argmax(np.where(mask, g, -np.inf), axis=-1).astype(np.int64)


def equality(device: str, num_envs: int = 64, steps: int = 30, seed: int = 0) -> dict:
    """numpy-on-CPU vs torch-on-device, the same episodes and actions."""
    from ldpd.sim import xp as X
    from ldpd.sim.batched import BatchedMergeEnv

    a = BatchedMergeEnv(CFG, num_envs=num_envs, seed=seed, array_backend="numpy")
    b = BatchedMergeEnv(CFG, num_envs=num_envs, seed=seed, device=device, array_backend="torch",
                        dtype=torch.float64)
    rng = np.random.default_rng(seed)
    out = {"device": device, "num_envs": num_envs, "steps": steps, "max_dx": 0.0, "max_dv": 0.0,
           "flags_equal": True, "obs_mask_reward_equal": True, "done_equal": True}
    for _ in range(steps):
        act = _actions(rng, np.asarray(a.action_masks()))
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
    from ldpd.bench import gym_steps_per_s
    from ldpd.sim.bench import batched_steps_per_s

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


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="ldpd.sim.devicecheck")
    p.add_argument("--device", default="cuda")
    p.add_argument("--sizes", default="1024,8192,32768")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--out", default="device_check.json")
    args = p.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("ldpd.sim.devicecheck: error: --device cuda but torch sees no GPU "
                         "(use --device cpu to run the same code on the CPU)")
    try:
        sizes = [int(s) for s in args.sizes.split(",") if s]
    except ValueError:
        raise SystemExit(f"ldpd.sim.devicecheck: error: --sizes={args.sizes!r}: expected "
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
    res = {"device": args.device, "device_name": name, "equality": eq, "speed": rows,
           "wall_s": time.perf_counter() - t0}
    with open(args.out, "w") as f:
        json.dump(res, f, indent=2)
    print(f"written {args.out} ({res['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()

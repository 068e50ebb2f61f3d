"""`make fidelity`: the batched backend (ldpd.sim.batched) against the highway backend.

    python -m ldpd.fidelity [--steps-per-config 200] [--episodes 300] [--out docs/fidelity.md]

(a) one-decision comparisons: states of MergeEnv episodes (random valid actions; half of them
    with ``terminate_on="never"`` so crashed cars and pending impacts occur), loaded into the
    batched env (``SimState.from_env``), one decision by its stepping code vs ``env.step``:
    positions within 1e-3 m, speeds within 1e-3 m/s, identical crash and lane flags, and the
    batched env's reward / observation / mask vs MergeEnv's. Mismatches are classified by whether
    an HV's MOBIL decision differs (the threshold-sensitive part of the dynamics).
(b) whole episodes: the same episode seeds on both backends (the batched env spawns episode
    ``e`` exactly as ``MergeEnv.reset(seed=e)``: ``ldpd.envs.spawn``), a fixed scripted policy
    (``rule_policy``: merge left when allowed, keep a gap, cruise near 20-25 m/s), N episodes
    per scenario x density: collision rate, success rate, average speed, PET with 95% intervals,
    and the number of episodes whose metrics agree pair by pair.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ldpd.envs.config import DENSITIES, SCENARIOS
from ldpd.envs.merge import MergeEnv
from ldpd.sim import SimState
from ldpd.sim.batched import BatchedMergeEnv
from ldpd.vocab import FASTER, IDLE, LANE_LEFT, SLOWER


def _valid(rng, mask):
    return np.array([rng.choice(np.flatnonzero(m)) for m in mask], dtype=np.int64)


def one_step(scenario: int, density: str, n_steps: int, seed: int, backend: str = "numpy"):
    out = {"n": 0, "ok": 0, "mobil": 0, "other": 0, "obs_mask_reward_ok": 0, "dpos": 0.0,
           "dv": 0.0}
    for term_on in ("cav_crash", "never"):
        cfg = {"scenario": scenario, "density": density, "terminate_on": term_on}
        env = MergeEnv(cfg)
        be = BatchedMergeEnv(cfg, num_envs=1, seed=0, array_backend=backend, pet=False)
        rng = np.random.default_rng(seed)
        ep = 0
        env.reset(seed=seed * 1000 + ep)
        while out["n"] < n_steps * (1 if term_on == "cav_crash" else 2):
            a = _valid(rng, env.action_masks())
            be.load_state(0, SimState.from_env(env), n_cav=env.n_cav)
            res = be.step_arrays(a[None] if backend == "numpy" else torch.as_tensor(a[None]))
            _, _, term, trunc, info = env.step(a)
            st = be.st.block(0).numpy()
            sc = env.scene()
            rows = {int(v): i for i, v in enumerate(st.vid) if st.present[i]}
            same = set(rows) == set(sc.vid.tolist())
            idx = np.array([rows.get(int(v), 0) for v in sc.vid], dtype=np.int64)
            dpos = float(max(np.abs(st.x[idx] - sc.x).max(initial=0),
                             np.abs(st.y[idx] - sc.y).max(initial=0)))
            dv = float(np.abs(st.speed[idx] - sc.speed).max(initial=0))
            flags = bool((st.crashed[idx] == sc.crashed).all() and (st.lane[idx] == sc.lane).all())
            ok = same and dpos < 1e-3 and dv < 1e-3 and flags
            out["n"] += 1
            out["ok"] += ok
            out["dpos"], out["dv"] = max(out["dpos"], dpos), max(out["dv"], dv)
            if not ok:
                hv = sc.kind == 1
                if not (st.target_lane[idx][hv] == sc.target_lane[hv]).all():
                    out["mobil"] += 1
                else:
                    out["other"] += 1
            omr = (np.allclose(np.asarray(res["rewards"][0]), info["agent_rewards"], atol=1e-4)
                   and np.allclose(np.asarray(be.observation()[0], dtype=np.float32),
                                   env._observe(), atol=1e-6)
                   and bool((np.asarray(be.action_masks()[0]) == env.action_masks()).all()))
            out["obs_mask_reward_ok"] += omr
            if term or trunc:
                ep += 1
                env.reset(seed=seed * 1000 + ep)
    return out


def rule_policy(obs: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """A fixed scripted policy on the observation ([..., A, K, F]) and mask ([..., A, 5]):
    change left when allowed (merging), else slow down when a vehicle is ahead in the same lane
    within 25 m, else speed up to 25 m/s... i.e. FASTER only below the 4th target speed, else
    IDLE. Deterministic, so equal observations give equal actions."""
    pres = obs[..., 1:, 0] > 0
    dx, dy = obs[..., 1:, 1] * 150.0, obs[..., 1:, 2] * 12.0
    close = (pres & (dx > 0) & (dx < 25.0) & (np.abs(dy) < 2.0)).any(axis=-1)
    speed = obs[..., 0, 3] * 45.0
    a = np.full(mask.shape[:-1], IDLE, dtype=np.int64)
    a = np.where(mask[..., FASTER] & (speed < 22.0) & ~close, FASTER, a)
    a = np.where(mask[..., SLOWER] & close, SLOWER, a)
    a = np.where(mask[..., LANE_LEFT], LANE_LEFT, a)
    return a


def _ci(vals):
    v = np.asarray([x for x in vals if not math.isnan(x)], dtype=float)
    if v.size == 0:
        return float("nan"), float("nan"), 0
    m = float(v.mean())
    h = 1.96 * float(v.std(ddof=1)) / math.sqrt(v.size) if v.size > 1 else float("nan")
    return m, h, int(v.size)


def episodes(scenario: int, density: str, n: int, seed0: int = 0, env_cfg: dict | None = None):
    """n episodes of ``rule_policy`` on both backends from the same episode seeds (``env_cfg``:
    more env keys, e.g. ``{"remove_exited": False}``, the lineage's episode)."""
    cfg = {"scenario": scenario, "density": density, **(env_cfg or {})}
    seeds = np.arange(seed0, seed0 + n, dtype=np.int64)
    t0 = time.perf_counter()
    hw = []
    env = MergeEnv(cfg)
    for s in seeds:
        obs, info = env.reset(seed=int(s))
        while True:
            obs, _, term, trunc, info = env.step(rule_policy(obs, info["action_mask"]))
            if term or trunc:
                hw.append(info["episode"])
                break
    t_hw = time.perf_counter() - t0
    t0 = time.perf_counter()
    be = BatchedMergeEnv(cfg, num_envs=n, seed=0)
    be._reset_envs(np.arange(n), seeds)
    bt = [None] * n
    for _ in range(be.horizon):
        acts = rule_policy(np.asarray(be.observation(), dtype=np.float32),
                           np.asarray(be.action_masks()))
        out = be.step_arrays(acts)
        for b in np.flatnonzero(out["done"]):
            if bt[b] is None:
                bt[b] = {k: float(out["episode"][k][b]) for k in out["episode"]}
        if all(x is not None for x in bt):
            break
    t_bt = time.perf_counter() - t0
    res = {"n": n, "t_highway": t_hw, "t_batched": t_bt}
    for name, rows in (("highway", hw), ("batched", bt)):
        res[name] = {
            "collision": _ci([float(r["collision"]) for r in rows]),
            "success": _ci([float(r["success"]) for r in rows]),
            "avg_speed": _ci([float(r["avg_speed"]) for r in rows]),
            "avg_pet": _ci([float(r["avg_pet"]) for r in rows]),
        }
    agree = 0
    for h, b in zip(hw, bt):
        same = (float(h["collision"]) == b["collision"] and float(h["steps"]) == b["steps"]
                and abs(float(h["avg_speed"]) - b["avg_speed"]) < 1e-3)
        agree += same
    res["paired_agree"] = agree
    return res


def _fmt(ci):
    m, h, k = ci
    return "nan" if math.isnan(m) else f"{m:.3f} ± {h:.3f}" if not math.isnan(h) else f"{m:.3f}"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="ldpd.fidelity")
    p.add_argument("--steps-per-config", type=int, default=200,
                   help="one-decision comparisons per scenario x density per terminate_on")
    p.add_argument("--episodes", type=int, default=300,
                   help="scripted-policy episodes per scenario x density (300 = full size)")
    p.add_argument("--out", default="docs/fidelity.md")
    args = p.parse_args(argv)
    from ldpd.native import libm_math

    if not libm_math():  # the comparison would measure numpy's SVML, not the simulator
        print("ldpd.fidelity: warning: numpy's AVX-512 math is on (see ldpd.NUMPY_AVX512): "
              "exp/log/power differ from the C library's in the last bit", file=sys.stderr)
    lines = ["# Fidelity: batched backend vs highway backend", "",
             "Generated by `python -m ldpd.fidelity` "
             f"(`--steps-per-config {args.steps_per_config} --episodes {args.episodes}`).", "",
             "## (a) one decision from the same state", "",
             "| scenario | density | comparisons | matched | MOBIL-related mismatches | other | "
             "obs/mask/reward equal | max dpos (m) | max dv (m/s) |",
             "|---|---|---|---|---|---|---|---|---|"]
    tot = [0, 0, 0, 0]
    t0 = time.perf_counter()
    for sc in SCENARIOS:
        for d in DENSITIES:
            r = one_step(sc, d, args.steps_per_config, seed=sc * 10 + DENSITIES.index(d))
            tot = [tot[0] + r["n"], tot[1] + r["ok"], tot[2] + r["mobil"], tot[3] + r["other"]]
            row = (f"| {sc} | {d} | {r['n']} | {r['ok']} | {r['mobil']} | {r['other']} | "
                   f"{r['obs_mask_reward_ok']} | {r['dpos']:.1e} | {r['dv']:.1e} |")
            lines.append(row)
            print(row, flush=True)
    lines += ["", f"Total: {tot[1]} / {tot[0]} matched; {tot[2]} mismatches with a differing "
              f"HV MOBIL target, {tot[3]} other ({time.perf_counter() - t0:.0f} s).", "",
              "## (b) whole episodes, scripted policy (`rule_policy`), same episode seeds on both backends", "",
              "95% intervals: mean ± 1.96 s.e. PET: mean of the per-episode avg PET over the "
              "episodes that have one.", "",
              "| scenario | density | N | metric | highway | batched | paired episodes equal |",
              "|---|---|---|---|---|---|---|"]
    times = []
    for sc in SCENARIOS:
        for d in DENSITIES:
            r = episodes(sc, d, args.episodes)
            times.append((sc, d, r["t_highway"], r["t_batched"]))
            for m in ("collision", "success", "avg_speed", "avg_pet"):
                row = (f"| {sc} | {d} | {r['n']} | {m} | {_fmt(r['highway'][m])} | "
                       f"{_fmt(r['batched'][m])} | {r['paired_agree']} / {r['n']} |")
                lines.append(row)
                print(row, flush=True)
    lines += ["", "Wall time of (b) (s): " + ", ".join(
        f"s{sc} {d}: highway {th:.1f}, batched {tb:.1f}" for sc, d, th, tb in times), ""]
    text = "\n".join(lines) + "\n"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(f"written {args.out}")


if __name__ == "__main__":
    main()

"""`make bench` section "batched": decision steps/s of the batched backend next to highway-env's.

Scenario 2, hard, ``terminate_on="never"`` (the scene stays full), random valid actions, resets
(and PET at each episode end) included, one process. Steps/s count every env's decision.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ldpd.bench import gym_steps_per_s, section


def random_valid(rng: np.random.Generator, mask: np.ndarray) -> np.ndarray:
    """A uniform valid action per [..., 5] mask row (Gumbel argmax)."""
    g = rng.gumbel(size=mask.shape)
    return np.argmax(np.where(mask, g, -np.inf), axis=-1).astype(np.int64)


def batched_steps_per_s(config: dict, num_envs: int, steps: int, seed: int = 0,
                        array_backend: str = "auto", device: str = "cpu", pet: bool = True,
                        torchrl: bool = False) -> float:
    from ldpd.sim.batched import BatchedMergeEnv

    env = BatchedMergeEnv(config, num_envs=num_envs, seed=seed, device=device,
                          array_backend=array_backend, pet=pet)
    rng = np.random.default_rng(seed)
    if torchrl:  # through TorchRL's step_and_maybe_reset, as a Collector drives it
        td = env.reset()
        t0 = time.perf_counter()
        for _ in range(steps):
            m = td["agents", "action_mask"].cpu().numpy()
            td["agents", "action"] = torch.from_numpy(random_valid(rng, m)).to(device)
            _, td = env.step_and_maybe_reset(td)
        return steps * num_envs / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for _ in range(steps):
        m = np.asarray(env.action_masks()) if env.xp is np else env.action_masks().cpu().numpy()
        a = random_valid(rng, m)
        out = env.step_arrays(a if env.xp is np else torch.as_tensor(a, device=device))
        done = out["done"]
        done = done if env.xp is np else done.cpu().numpy()
        if done.any():
            env._reset_envs(np.flatnonzero(done), None)
        env.observation(), env.global_state()  # what a step returns
    return steps * num_envs / (time.perf_counter() - t0)


@section("batched")
def bench_batched(args) -> None:
    base = {"scenario": 2, "density": "hard", "terminate_on": "never"}
    n = max(1, args.steps)
    ref = gym_steps_per_s(base, min(n, 600))
    print("== batched backend (ldpd.sim.batched): scenario 2, hard, random valid actions ==")
    print(f"{'path':<58}{'decisions/s':>12}{'x highway':>11}")
    print(f"{'highway backend (MergeEnv, one core)':<58}{ref:>12.1f}{1.0:>11.2f}")
    budget = 400 * 1024  # env-steps per measurement, split over the batch
    for B in (1, 64, 256, 1024):
        steps = max(20, min(n, budget // B))
        for backend in ("numpy", "torch"):
            sps = batched_steps_per_s(base, B, steps, array_backend=backend)
            label = f"batched B={B}, {backend} arrays ({steps} steps)"
            print(f"{label:<58}{sps:>12.1f}{sps / ref:>11.1f}")
    B = 1024
    sps = batched_steps_per_s(base, B, 40, torchrl=True)
    print(f"{'batched B=1024, numpy arrays, TorchRL step_and_maybe_reset':<58}{sps:>12.1f}"
          f"{sps / ref:>11.1f}")
    sps = batched_steps_per_s(base, B, 40, pet=False)
    print(f"{'batched B=1024, numpy arrays, pet=False':<58}{sps:>12.1f}{sps / ref:>11.1f}")
    if torch.cuda.is_available():
        for B in (1024, 8192):
            sps = batched_steps_per_s(base, B, 40, array_backend="torch", device="cuda")
            print(f"{f'batched B={B}, torch arrays on cuda':<58}{sps:>12.1f}{sps / ref:>11.1f}")
    frames = 20_000 * 100
    print(f"paper budget (20 000 episodes x 100 decisions = {frames:,} env-steps) at "
          f"{sps:,.0f}/s: {frames / sps / 60:.1f} min of simulation per run")

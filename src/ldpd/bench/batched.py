"""`make bench` section "batched": decision steps/s of the batched backend next to highway-env's.

Scenario 2, hard, ``terminate_on="never"`` (the scene stays full), random valid actions, resets
(and PET at each episode end) included, one process. Steps/s count every env's decision.
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch

from ldpd.sim import cframe
from ldpd.sim import physics as P
from ldpd.sim.batched import BatchedMergeEnv
from ldpd.sim.workers import WorkerBatchedEnv

from . import section
from .env import gym_steps_per_s


def random_valid(rng: np.random.Generator, mask: np.ndarray) -> np.ndarray:
    """A uniform valid action per [..., 5] mask row (Gumbel argmax)."""
    g = rng.gumbel(size=mask.shape)
    return np.argmax(np.where(mask, g, -np.inf), axis=-1).astype(np.int64)


def batched_steps_per_s(config: dict, num_envs: int, steps: int, seed: int = 0,
                        array_backend: str = "auto", device: str = "cpu", pet: bool = True,
                        torchrl: bool = False, workers: int = 1) -> float:
    if workers > 1:  # ldpd.sim.workers: TorchRL interface only

        env = WorkerBatchedEnv(config, num_envs=num_envs, workers=workers, seed=seed, pet=pet)
        torchrl = True
    else:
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
        sps = steps * num_envs / (time.perf_counter() - t0)
        env.close()
        return sps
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
    n = max(1, args.steps)
    cores = os.cpu_count() or 1
    # One intra-op thread, as the trainer runs (threads=1): idle torch threads spinning in
    # this process would take a core from the workers.
    torch.set_num_threads(1)
    base = {"scenario": 2, "density": "hard", "terminate_on": "never"}
    ref = gym_steps_per_s(base, min(n, 600))
    print("== batched backend (ldpd.sim.batched): scenario 2, hard, random valid actions, "
          "terminate_on=never (the scene stays full) ==")
    print(f"{'path':<62}{'decisions/s':>12}{'x highway':>11}")
    print(f"{'highway backend (MergeEnv, one process)':<62}{ref:>12.1f}{1.0:>11.2f}")
    budget = 400 * 1024  # env-steps per measurement, split over the batch
    for B in (1, 64, 256, 1024):
        steps = max(20, min(n, budget // B))
        for backend in ("numpy", "torch"):
            sps = batched_steps_per_s(base, B, steps, array_backend=backend)
            label = f"batched B={B}, {backend} arrays ({steps} steps)"
            print(f"{label:<62}{sps:>12.1f}{sps / ref:>11.1f}")
    B = 1024
    rows = [("batched B=1024, TorchRL step_and_maybe_reset (one process)", {"torchrl": True}),
            ("batched B=1024, pet=False (one process)", {"pet": False})]
    if cores > 1:
        rows.append((f"batched B=1024, env.workers={min(cores, 2)} (TorchRL interface)",
                     {"workers": min(cores, 2)}))
    best = 0.0
    for label, kw in rows:
        sps = batched_steps_per_s(base, B, 60, **kw)
        best = max(best, sps) if "pet" not in kw else best
        print(f"{label:<62}{sps:>12.1f}{sps / ref:>11.1f}")
    # The paper's termination: random drivers crash within ~10 steps, so about a tenth of the
    # envs reset (and compute PET) at every step.
    paper = {"scenario": 2, "density": "hard"}
    ref2 = gym_steps_per_s(paper, min(n, 600))
    print("-- the same with terminate_on=cav_crash (the default): short episodes, resets --")
    print(f"{'highway backend (MergeEnv, one process)':<62}{ref2:>12.1f}{1.0:>11.2f}")
    for label, kw in [("batched B=1024, TorchRL step_and_maybe_reset (one process)",
                       {"torchrl": True})] + ([(f"batched B=1024, env.workers={min(cores, 2)}",
                                                {"workers": min(cores, 2)})] if cores > 1 else []):
        sps = batched_steps_per_s(paper, B, 60, **kw)
        print(f"{label:<62}{sps:>12.1f}{sps / ref2:>11.1f}")
    if torch.cuda.is_available():
        for B in (1024, 8192):
            sps = batched_steps_per_s(base, B, 40, array_backend="torch", device="cuda")
            print(f"{f'batched B={B}, torch arrays on cuda':<62}{sps:>12.1f}{sps / ref:>11.1f}")
    frames = 20_000 * 100
    print(f"paper budget (20 000 episodes x 100 decisions = {frames:,} env-steps) at "
          f"{best:,.0f}/s: {frames / best / 60:.1f} min of simulation per run")


def frame_us(config: dict, num_envs: int, frames: int, seed: int = 0) -> float:
    """Microseconds per simulation frame (``physics._frame``) of a batched state, full scene."""
    env = BatchedMergeEnv(config, num_envs=num_envs, seed=seed)
    st = env.st.copy()
    P._frame(st, st.dt)  # the C frame's first call builds its struct and buffers
    t0 = time.perf_counter()
    for _ in range(frames):
        P._frame(st, st.dt)
    return 1e6 * (time.perf_counter() - t0) / frames


@section("frame")
def bench_frame(args) -> None:
    """The simulation frame in C (ldpd.sim.cframe) against the array code, in the same run: one
    frame alone, and whole decisions (meta-actions, 3 frames, observations, rewards, PET)."""
    torch.set_num_threads(1)
    if cframe.load() is None:
        print("== frame: the C frame is not built here (see the log line); nothing to compare ==")
        return
    base = {"scenario": 2, "density": "hard", "terminate_on": "never"}
    print("== simulation frame: C (ldpd.sim.cframe) vs the array code, scenario 2 hard, "
          "terminate_on=never, one process ==")
    print(f"{'':<44}{'array code':>12}{'C frame':>12}{'x':>8}")
    for B in (1, 8, 64, 1024):
        n = max(20, min(2000, 40_000 // B))
        with cframe.array_code():
            slow = frame_us(base, B, max(10, n // 10))
        fast = frame_us(base, B, n)
        print(f"{f'one frame, B={B} (us)':<44}{slow:>12.0f}{fast:>12.0f}{slow / fast:>8.1f}")
    for B in (8, 64, 1024):
        steps = max(20, min(args.steps, 100 * 1024 // B))
        with cframe.array_code():
            slow = batched_steps_per_s(base, B, max(10, steps // 4))
        fast = batched_steps_per_s(base, B, steps)
        print(f"{f'decisions/s, B={B}':<44}{slow:>12.0f}{fast:>12.0f}{fast / slow:>8.1f}")

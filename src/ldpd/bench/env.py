"""`make bench` sections "env" and "record": the highway backend's env and the MCAP recorder."""

from __future__ import annotations

import shutil
import tempfile
import time

import numpy as np
import torch

from ldpd.envs.merge import MergeEnv
from ldpd.environment import make_env
from ldpd.vocab import ACTION, ALIVE, IDLE

from . import section


def _random_valid(rng, mask):
    return np.array([rng.choice(np.flatnonzero(m)) for m in mask], dtype=np.int64)


def gym_steps_per_s(config: dict, steps: int, seed: int = 0) -> float:
    """Decision steps/s of the gymnasium env with random valid actions (resets included)."""
    env = MergeEnv(config=config)
    rng = np.random.default_rng(seed)
    _, info = env.reset(seed=seed)
    ep = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, info = env.step(_random_valid(rng, info["action_mask"]))
        if term or trunc:
            ep += 1
            _, info = env.reset(seed=seed + ep)
    return steps / (time.perf_counter() - t0)


@section("env")
def bench_env(args) -> None:
    # Scenario 2, hard, fixed seeds, random valid actions. terminate_on="never" keeps the scene
    # full for the whole 100 steps (random drivers crash within a few steps at hard density, and
    # a benchmark of resets says little about stepping).
    base = {"scenario": 2, "density": "hard", "terminate_on": "never"}
    n = args.steps
    fast = gym_steps_per_s(base, n)
    stock = gym_steps_per_s({**base, "observation_backend": "highway", "fast_road": False}, n)
    obs_only = gym_steps_per_s({**base, "fast_road": False}, n)
    print("== env: scenario 2, hard, random valid actions, one core ==")
    print(f"{'path':<52}{'decisions/s':>12}")
    print(f"{'(a) ldpd env (numpy obs, vectorised road)':<52}{fast:>12.1f}")
    print(f"{'(b) same env, stock Kinematics obs and Road':<52}{stock:>12.1f}")
    print(f"{'    (numpy obs, stock Road)':<52}{obs_only:>12.1f}")
    print(f"{'ratio (a)/(b)':<52}{fast / stock:>12.2f}")

    for workers in (1, 2):
        env = make_env(2, "hard", num_envs=workers, seed=0, terminate_on="never")
        env.rollout(5, break_when_any_done=False)  # warm-up (worker start)
        t0 = time.perf_counter()
        steps = max(1, n // workers)
        env.rollout(steps, break_when_any_done=False)
        sps = steps * workers / (time.perf_counter() - t0)
        kind = "MergeTorchEnv" if workers == 1 else f"ParallelEnv({workers})"
        print(f"{'TorchRL ' + kind:<46}{sps:>12.1f}")
        env.close()




@section("record")
def bench_record(args) -> None:
    """Cost of MCAP recording inside the env: off, the default (every 100th training episode)
    and every episode, on the same seeded rollouts."""
    def idle(td):  # the same actions in every variant, so the same episodes
        td.set(ACTION, torch.full_like(td.get(ALIVE), IDLE, dtype=torch.int64))
        return td

    def run(every: int) -> float:
        tmp = tempfile.mkdtemp()
        try:
            rec = {"run_dir": tmp, "train_every": every, "config": {}} if every else None
            env = make_env(2, "hard", seed=0, record=rec)
            env.rollout(3, idle, break_when_any_done=False)
            t0 = time.perf_counter()
            env.rollout(args.steps, idle, break_when_any_done=False)
            dt = time.perf_counter() - t0
            env.close()
            return args.steps / dt
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    off, default, every = run(0), run(100), run(1)
    print("== record: scenario 2, hard, TorchRL env, every CAV cruising (IDLE) ==")
    print(f"{'recording':<40}{'steps/s':>10}{'slowdown':>10}")
    print(f"{'off':<40}{off:>10.1f}{0:>9.1f}%")
    print(f"{'every 100th episode (default)':<40}{default:>10.1f}{100 * (1 - default / off):>9.1f}%")
    print(f"{'every episode':<40}{every:>10.1f}{100 * (1 - every / off):>9.1f}%")

"""Evaluation as the paper does it: whole episodes on fixed seeds, metrics aggregated.

``run_episodes`` drives a one-env backend (``ldpd.environment.make_env(num_envs=1)``) with any
``act(td, env) -> td`` (a student policy, or a driver such as the teacher driving every CAV),
records each episode to MCAP when given a recorder, and returns the env's per-episode metrics
(``env.episode_end(0)``). A driver with a ``reasoning(b)`` method has its text recorded with
each frame. ``summarise`` turns the metrics into the paper's numbers.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from ldpd.record.frames import make_frame
from ldpd.vocab import DONE, EPISODE_SEED, REWARD

Act = Callable[[TensorDict, object], TensorDict]


def student_act(actor, deterministic: bool = True, device: str | torch.device = "cpu") -> Act:
    """The student policy as a driver; it runs on ``device`` whatever device the env is on."""
    device = torch.device(device)
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM

    def act(td, env):
        with torch.no_grad(), set_exploration_type(mode):
            if td.device == device:
                return actor(td)
            return actor(td.to(device)).to(td.device)

    return act


def run_episodes(env, act: Act, seeds, recorder=None, phase: str = "eval",
                 episode_offset: int = 0, meta: dict | None = None) -> list[dict]:
    """Play one episode per seed; returns each episode's metrics (``env.episode_end(0)``)."""
    reasoning = getattr(act, "reasoning", None)
    out = []
    for k, seed in enumerate(seeds):
        td = env.reset(TensorDict({EPISODE_SEED: torch.tensor([int(seed)])}, []))
        recording = False
        if recorder is not None:
            n_cav, n_hv = env.counts([0])
            recording = recorder.start_episode(
                episode_offset + k, {"seed": int(seed), "phase": phase, "scenario": env.scenario,
                                     "density": env.density, "n_cav": int(n_cav[0]),
                                     "n_hv": int(n_hv[0]), **(meta or {})})
        while True:
            td = act(td, env)
            td = env.step(td)
            if recording:
                recorder.log_step(make_frame(env.scenes([0])[0], td, td.get(("next", *REWARD)),
                                             reasoning(0) if reasoning is not None else None))
            if bool(td.get(("next", DONE))):
                break
            td = step_mdp(td)
        metrics = env.episode_end(0)
        metrics["seed"] = int(seed)
        if recording:
            recorder.end_episode(metrics)
        out.append(metrics)
    return out


def _nanmean(xs) -> float:
    xs = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return float(np.mean(xs)) if xs else float("nan")


def summarise(episodes: list[dict]) -> dict:
    rewards = [e["reward"] for e in episodes]
    pets = [p for e in episodes for p in e["pet"]]
    return {
        "episodes": len(episodes),
        "reward": float(np.mean(rewards)),
        "reward_std": float(np.std(rewards)),
        "collision_rate": float(np.mean([bool(e["collision"]) for e in episodes])),
        "success_rate": float(np.mean([bool(e["success"]) for e in episodes])),
        "avg_speed": _nanmean([e["avg_speed"] for e in episodes]),
        "avg_pet": float(np.mean(pets)) if pets else float("nan"),
    }


def run_episodes_batched(env, act: Act, seeds) -> list[dict]:
    """The same protocol on the batched backend: every seed is one env of the batch, all played
    at once; each env's metrics are taken on its first done step (later steps are ignored)."""
    B = env.batch_size[0]
    if B != len(seeds):
        raise ValueError(f"the batched env has {B} envs for {len(seeds)} seeds")
    td = env.reset(TensorDict({EPISODE_SEED: torch.as_tensor(list(seeds)).reshape(B, 1)}, [B]))
    out: list[dict | None] = [None] * B
    while any(o is None for o in out):
        td = act(td, env)
        td = env.step(td)
        done = td.get(("next", DONE)).reshape(-1)
        for b in done.nonzero().reshape(-1).tolist():
            if out[b] is None:  # the env's own end-of-episode dict, as on the highway backend
                out[b] = {**env.episode_end(b), "seed": int(seeds[b])}
        td = step_mdp(td)
    return out

"""Evaluation as the paper does it: whole episodes on fixed seeds, metrics aggregated.

``run_episodes`` drives a single ``MergeTorchEnv`` with any ``act(td, env) -> td`` (a student
policy, or the teacher driving every CAV), records each episode to MCAP when given a recorder,
and returns the env's per-episode metrics. ``summarise`` turns those into the paper's numbers.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDict

Act = Callable[[TensorDict, object], TensorDict]


def student_act(actor, deterministic: bool = True) -> Act:
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM

    def act(td, env):
        with torch.no_grad(), set_exploration_type(mode):
            return actor(td)

    return act


def make_frame(scene, td: TensorDict, reward: torch.Tensor,
               reasoning: list[str] | None = None) -> dict:
    """One MCAP frame (ldpd.record's format): the agents' observation, mask and action at a
    decision step, the reward it earned, and the vehicles as that step left them (``scene``, so
    a crash shows in the episode's last frame)."""
    agents = td.get("agents")
    rows = scene.agent_vehicle
    vehicle_id = np.where(rows >= 0, scene.vid[np.clip(rows, 0, None)] if scene.n else -1, -1)
    frame = {
        "step": int(scene.step),
        "t": float(scene.t),
        "vehicles": scene.frame(),
        "agents": {
            "vehicle_id": vehicle_id.astype(np.int64),
            "observation": agents.get("observation").numpy(),
            "action_mask": agents.get("action_mask").numpy(),
            "action": agents.get("action").numpy().astype(np.int64),
            "reward": reward.reshape(-1).numpy().astype(np.float64),
            "alive": agents.get("alive").numpy(),
        },
    }
    if ("agents", "teacher_action") in td.keys(True) and bool(
            td.get(("agents", "teacher_valid")).any()):
        frame["teacher"] = {
            "action": agents.get("teacher_action").numpy().astype(np.int64),
            "corrected": agents.get("teacher_corrected").numpy()
            if "teacher_corrected" in agents.keys() else np.zeros(len(vehicle_id), bool),
            "reasoning": list(reasoning) if reasoning else [""] * len(vehicle_id),
        }
    return frame


def run_episodes(env, act: Act, seeds, recorder=None, phase: str = "eval",
                 episode_offset: int = 0, meta: dict | None = None) -> list[dict]:
    """Play one episode per seed; returns each episode's metrics (env's ``info['episode']``)."""
    from torchrl.envs.utils import step_mdp

    out = []
    base = env.env  # the MergeEnv under the TorchRL wrapper
    for k, seed in enumerate(seeds):
        td = env.reset(TensorDict({"episode_seed": torch.tensor([int(seed)])}, []))
        recording = recorder is not None and recorder.start_episode(
            episode_offset + k, {"seed": int(seed), "phase": phase, "scenario": env.scenario,
                                 "density": env.density, "n_cav": base.n_cav,
                                 "n_hv": base.n_hv, **(meta or {})})
        while True:
            td = act(td, env)
            td = env.step(td)
            if recording:
                recorder.log_step(make_frame(base.scene(), td, td.get(("next", "agents", "reward")),
                                             getattr(act, "last_reasoning", None)))
            if bool(td.get(("next", "done"))):
                break
            td = step_mdp(td)
        metrics = dict(env.last_info["episode"])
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
    from torchrl.envs.utils import step_mdp

    B = env.batch_size[0]
    if B != len(seeds):
        raise ValueError(f"the batched env has {B} envs for {len(seeds)} seeds")
    td = env.reset(TensorDict({"episode_seed": torch.as_tensor(list(seeds)).reshape(B, 1)}, [B]))
    out: list[dict | None] = [None] * B
    while any(o is None for o in out):
        td = act(td, env)
        td = env.step(td)
        done = td.get(("next", "done")).reshape(-1)
        ep = td.get(("next", "episode"))
        for b in done.nonzero().reshape(-1).tolist():
            if out[b] is None:
                m = {k: float(ep.get(k)[b]) for k in ep.keys()}
                out[b] = {**m, "success": bool(m["success"]), "collision": bool(m["collision"]),
                          "pet": list(env.episode_pets(b)), "seed": int(seeds[b])}
        td = step_mdp(td)
    return out

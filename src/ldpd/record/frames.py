"""One MCAP frame from a decision step: what the evaluation loop and the training recorder log.

The frame format itself is documented in docs/record.md; this builds it from the tensordict
keys of ``ldpd.vocab`` and a ``Scene`` (``ldpd.envs.scene``).
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from ldpd.vocab import AGENTS, TEACHER_ACTION, TEACHER_VALID


def make_frame(scene, td: TensorDictBase, reward: torch.Tensor,
               reasoning: list[str] | None = None) -> dict:
    """The agents' observation, mask and action at a decision step (``td``, one env), the
    reward it earned, and the vehicles as that step left them (``scene``, so a crash shows in
    the episode's last frame); the teacher's advice where it was active."""
    agents = td.get(AGENTS)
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
    if TEACHER_ACTION in td.keys(True) and bool(td.get(TEACHER_VALID).any()):
        frame["teacher"] = {
            "action": agents.get("teacher_action").numpy().astype(np.int64),
            "corrected": agents.get("teacher_corrected").numpy()
            if "teacher_corrected" in agents.keys() else np.zeros(len(vehicle_id), bool),
            "reasoning": list(reasoning) if reasoning else [""] * len(vehicle_id),
        }
    return frame

"""Policy distillation (paper eq. actor_loss): L = J(theta) + lambda * E_s KL(pi_T || pi_theta).

The teacher writes ``("agents", "teacher_probs")`` (``ldpd.teacher.teacher.teacher_probs``:
1 - eps (k - 1) on its action, eps on the k - 1 other available actions, 0 on masked ones) and
``("agents", "teacher_valid")``; the KL is
averaged over slots that are alive and have a valid teacher answer. lambda decays linearly from
``lambda0`` to zero over the teaching phase, after which the students learn alone.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from ldpd.vocab import ALIVE, TEACHER_PROBS, TEACHER_VALID

def kl_divergence(teacher_probs: torch.Tensor, student_logp: torch.Tensor) -> torch.Tensor:
    """KL(p_T || p_S) per row; zero-probability teacher actions contribute nothing (not NaN)."""
    pos = teacher_probs > 0
    safe_t = torch.where(pos, teacher_probs, torch.ones_like(teacher_probs))
    # where() instead of multiplying by a mask: masked student log-probs may be -inf or huge
    terms = torch.where(pos, teacher_probs * (safe_t.log() - student_logp),
                        torch.zeros_like(teacher_probs))
    return terms.sum(-1)


def kl_to_teacher(actor, td: TensorDictBase, dist=None) -> torch.Tensor | None:
    """Mean KL(teacher || student) over alive slots with a valid teacher answer, or None.
    ``dist``: the student's distribution on ``td`` where a forward already made it (the
    loss's), else the actor runs."""
    if TEACHER_PROBS not in td.keys(True):
        return None
    valid = td.get(TEACHER_VALID) & td.get(ALIVE)
    if not valid.any():
        return None
    if dist is None:
        dist = actor.get_dist(td.clone(False))
    logp = torch.log_softmax(dist.logits, dim=-1)
    kl = kl_divergence(td.get(TEACHER_PROBS), logp)
    return kl[valid].mean()


def kl_weight(episode: int, lambda0: float, teaching_episodes: int,
              floor: float = 0.0, floor_until: int = 0) -> float:
    """Linear decay from lambda0 at episode 0 to zero at the end of the teaching phase (the
    paper), never below ``floor`` (``teaching.lambda_floor``, 0 in the paper). With
    ``floor_until`` > ``teaching_episodes`` the floor itself decays linearly from the end of
    teaching to zero at that episode (0: the floor holds to the end)."""
    if floor_until > 0:
        span = floor_until - max(teaching_episodes, 0)
        if span <= 0:
            raise ValueError(f"floor_until={floor_until}: must come after the teaching phase "
                             f"({teaching_episodes} episodes)")
        floor = float(floor) * min(max((floor_until - episode) / span, 0.0), 1.0)
    if teaching_episodes <= 0 or episode >= teaching_episodes:
        return float(floor)
    return max(float(lambda0) * (1.0 - episode / teaching_episodes), float(floor))

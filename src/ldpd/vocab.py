"""The platform's vocabulary, defined once: the five actions and the tensordict keys.

Every module that names an action or a key imports it from here (the bottom layer: this module
imports nothing of ldpd), so the data contract between env, teacher, students and recorder is
one list a reader can check.

Actions are highway-env's DiscreteMetaAction set in its order; ``ACTION_LABELS`` are the paper's
names for the same five.
"""

from __future__ import annotations

from enum import IntEnum


class Action(IntEnum):
    LANE_LEFT = 0
    IDLE = 1
    LANE_RIGHT = 2
    FASTER = 3
    SLOWER = 4


ACTIONS: tuple[str, ...] = tuple(a.name for a in Action)  # index -> highway-env's name
ACTION_LABELS = ("change left", "cruise", "change right", "speed up", "slow down")
N_ACTIONS = len(Action)
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = (int(a) for a in Action)


def action_name(a: int) -> str:
    """The action's name, or the number as text when it is not one (a corrupt recording)."""
    return ACTIONS[a] if 0 <= int(a) < N_ACTIONS else str(int(a))


# ---------------------------------------------------------------------------- tensordict keys
AGENTS = "agents"  # the agent group: one entry per CAV slot
OBSERVATION = (AGENTS, "observation")  # float32 [A, K, F]
ACTION_MASK = (AGENTS, "action_mask")  # bool [A, 5]
ALIVE = (AGENTS, "alive")  # bool [A]: a CAV drives in this slot
ACTION = (AGENTS, "action")  # int64 [A]
REWARD = (AGENTS, "reward")  # float32 [A, 1]
# float32 [A, 1], with env regional_reward=True only: MARL_CAVs' regional reward
REGIONAL_REWARD = (AGENTS, "regional_reward")
LOGITS = (AGENTS, "logits")
ACTION_LOG_PROB = (AGENTS, "action_log_prob")
STATE_VALUE = (AGENTS, "state_value")
ADVANTAGE = (AGENTS, "advantage")
VALUE_TARGET = (AGENTS, "value_target")
AGENT_DONE = (AGENTS, "done")  # training batch only (the env keeps done at the root)
AGENT_TERMINATED = (AGENTS, "terminated")
STATE = "state"  # float32 [S, 8]: the centralised critic's input
DONE, TERMINATED, TRUNCATED = "done", "terminated", "truncated"
EPISODE = "episode"  # the finished episode's metrics, on its done step
EPISODE_KEYS = ("reward", "success", "collision", "avg_speed", "avg_pet", "n_cav", "steps")
EPISODE_SEED = "episode_seed"  # reset input: play this episode seed

# Written by the teacher transform (ldpd.teacher.transform).
TEACHER_ACTION = (AGENTS, "teacher_action")  # int64 [A], -1 where no advice
TEACHER_PROBS = (AGENTS, "teacher_probs")  # float32 [A, 5]
TEACHER_VALID = (AGENTS, "teacher_valid")  # bool [A]
TEACHER_CORRECTED = (AGENTS, "teacher_corrected")  # bool [A]
# teaching.labels=async: the label's ticket (job * num_envs + env), -1 when none is pending
TEACHER_TICKET = (AGENTS, "teacher_ticket")  # int64 [A]
TEACHER_KEYS = {"action": TEACHER_ACTION, "probs": TEACHER_PROBS, "valid": TEACHER_VALID,
                "corrected": TEACHER_CORRECTED, "ticket": TEACHER_TICKET}

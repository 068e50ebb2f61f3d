"""The teacher as a TorchRL transform over several in-process envs."""

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from ldpd.config import TeacherConfig
from ldpd.environment import SerialMergeEnv, make_env, teacher_transform
from ldpd.teacher.transform import make_teacher


def test_teacher_over_two_envs_asks_only_about_reset_envs():
    env = make_env(1, "easy", num_envs=2, seed=0,  # parallel=True, but a teacher keeps them here
                   teacher=make_teacher(OmegaConf.structured(TeacherConfig(kind="expert"))))
    assert isinstance(env.base_env, SerialMergeEnv)
    t = teacher_transform(env)
    td = env.reset()
    assert t.teacher.stats_dict()["teacher/decisions"] == 2  # one decision per env
    assert td["agents", "teacher_valid"].any(dim=-1).all()
    env.reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, [2]))
    assert t.teacher.stats_dict()["teacher/decisions"] == 3  # only the reset env was asked
    roll = env.rollout(4, break_when_any_done=False)
    assert t.teacher.stats_dict()["teacher/decisions"] == 3 + 2 + 2 * 4  # rollout resets first
    probs = roll["agents", "teacher_probs"][roll["agents", "teacher_valid"]]
    assert torch.allclose(probs.sum(-1), torch.ones(len(probs)))
    t.active = False  # after the teaching phase: neutral advice, no call
    roll = env.rollout(3, break_when_any_done=False)
    assert t.teacher.stats_dict()["teacher/decisions"] == 13
    assert not roll["next", "agents", "teacher_valid"].any()

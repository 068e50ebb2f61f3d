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


def test_neutral_advice_after_teaching_keeps_the_other_envs_on_a_partial_reset():
    """Untaught, a partial reset clears the reset env's advice and leaves the other's as it
    was; a step clears every env's."""
    env = make_env(1, "easy", num_envs=2, seed=0,
                   teacher=make_teacher(OmegaConf.structured(TeacherConfig(kind="expert"))))
    t = teacher_transform(env)
    td = env.reset()
    before = td["agents", "teacher_action"].clone()
    assert td["agents", "teacher_valid"].any(dim=-1).all()
    text = t.reasoning(1)
    assert text and t.reasoning(0)  # the teacher's reasoning, recorded with each frame
    t.active = False
    td.set("_reset", torch.tensor([[True], [False]]))  # as a collector resets: the step's data
    td = env.reset(td)
    assert not td["agents", "teacher_valid"][0].any()
    assert (td["agents", "teacher_action"][0] == -1).all()
    assert torch.equal(td["agents", "teacher_action"][1], before[1])  # env 1 kept its advice
    assert t.reasoning(0) is None and t.reasoning(1) == text  # and its reasoning
    td = env.step(env.rand_action(td))
    assert not td["next", "agents", "teacher_valid"].any()
    assert (td["next", "agents", "teacher_probs"] == 0).all()
    assert t.reasoning(0) is None and t.reasoning(1) is None


def test_executor_acts_as_its_actor_unless_the_teacher_acts_or_a_shield_corrects():
    """What lets a population sample an LDPD run in its stacked forward."""
    from ldpd.environment import make_policy
    from ldpd.students.networks import make_actor
    from ldpd.teacher.teacher import make_safety_checker

    env = make_env(1, "easy", num_envs=2, seed=0,
                   teacher=make_teacher(OmegaConf.structured(TeacherConfig(kind="expert"))))
    obs = env.observation_spec["agents", "observation"].shape[-2:]
    actor = make_actor(tuple(obs), 5, [16])
    acting = make_policy(actor, env, execute="teacher")
    student = make_policy(actor, env, execute="student")
    shielded = make_policy(actor, env, execute="student", shield=make_safety_checker(None, 0))
    assert (acting.acts_as_actor(), student.acts_as_actor(), shielded.acts_as_actor()) == (
        False, True, False)
    teacher_transform(env).active = False  # the teaching phase is over
    assert (acting.acts_as_actor(), student.acts_as_actor(), shielded.acts_as_actor()) == (
        True, True, False)

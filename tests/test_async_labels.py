"""teaching.labels=async: the collector never waits for the teacher; late labels are invalid."""

import time

import pytest
import torch
from omegaconf import OmegaConf
from torchrl.collectors import Collector

from ldpd.config import ExperimentConfigError, TeacherConfig, compose_config
from ldpd.environment import make_env, teacher_transform
from ldpd.teacher.teacher import Teacher
from ldpd.teacher.transform import make_teacher
from ldpd.vocab import ALIVE, TEACHER_ACTION, TEACHER_KEYS, TEACHER_TICKET, TEACHER_VALID


def _idle_policy(td):
    td.set(("agents", "action"), torch.ones(td.get(ALIVE).shape, dtype=torch.int64))  # IDLE
    return td


def _batch(labels: str, teacher, steps: int = 20, num_envs: int = 3):
    env = make_env(2, "hard", num_envs=num_envs, seed=5, backend="batched", teacher=teacher,
                   labels=labels)
    col = Collector(env, _idle_policy, frames_per_batch=num_envs * steps, total_frames=-1)
    t0 = time.perf_counter()
    batch = next(iter(col))
    return env, col, batch, time.perf_counter() - t0


def _expert():
    return make_teacher(OmegaConf.structured(TeacherConfig(kind="expert")), seed=0)


def test_async_labels_given_time_equal_the_synchronous_ones():
    env_s, col_s, sync, _ = _batch("sync", _expert())
    env_a, col_a, late_batch, _ = _batch("async", _expert())
    t = teacher_transform(env_a)
    assert (late_batch.get(TEACHER_TICKET) >= 0).all()  # every step was handed to the thread
    assert not late_batch.get(TEACHER_VALID).any()  # nothing is written at the step itself
    assert t.fill(late_batch, wait_s=60.0) == 0  # all 20 x 3 labels arrived
    for key in ("action", "probs", "valid", "corrected"):
        assert torch.equal(late_batch.get(TEACHER_KEYS[key]), sync.get(TEACHER_KEYS[key])), key
    alive = int(sync.get(ALIVE).sum())
    assert t.stats()["teacher/labels_async"] == alive and t.stats()["teacher/labels_late"] == 0
    assert (sync.get(TEACHER_TICKET) == -1).all()  # synchronous: no tickets
    col_s.shutdown()
    col_a.shutdown()
    t.close()


def test_a_slow_llm_costs_labels_not_collector_time(fake_llm):
    """Every answer takes 0.25 s: 20 synchronous steps would wait >= 5 s for the teacher."""
    fake_llm.responder = lambda body: {"stall": 0.25, "text": "Final Answer: SLOWER"}
    cfg = TeacherConfig(kind="llm", model="openai/fake", api_base=fake_llm.api_base,
                        use_tools=False, max_turns=1, cache_mode="off", timeout_s=5.0)
    teacher = Teacher.from_config(OmegaConf.structured(cfg))
    # litellm's first import takes seconds: make it before the clock starts
    teacher.decide_many(make_env(2, "hard", num_envs=1, seed=5, backend="batched").scenes())
    env, col, batch, wall = _batch("async", teacher, steps=20, num_envs=2)
    t = teacher_transform(env)
    assert wall < 3.0, wall  # the collector did not wait for 20 rounds of 0.25 s
    late = t.fill(batch, wait_s=0.6)  # the first two or three of the 21 rounds are in
    alive = int(batch.get(ALIVE).sum())
    valid = batch.get(TEACHER_VALID)
    assert late == alive - int(valid.sum()) and 0 < late < alive  # some came, most did not
    assert t.stats()["teacher/labels_late"] == late
    assert t.stats()["teacher/labels_late_rate"] == pytest.approx(late / alive)
    # what arrived is the model's answer where the Safety Checker let it stand
    acts = batch.get(TEACHER_ACTION)[valid]
    corrected = batch.get(TEACHER_KEYS["corrected"])[valid]
    assert (acts[~corrected] == 4).all()  # SLOWER
    assert (batch.get(TEACHER_ACTION)[~valid] == -1).all()
    col.shutdown()
    t.close()


def test_async_labels_need_the_student_to_act():
    with pytest.raises(ExperimentConfigError, match="teaching.execute=student"):
        compose_config(["algo=ldpd", "teaching.labels=async"])
    with pytest.raises(ExperimentConfigError, match="allowed values are sync, async"):
        compose_config(["algo=ldpd", "teaching.labels=later"])
    cfg = compose_config(["algo=ldpd", "teaching.labels=async", "teaching.execute=student"])
    assert cfg.teaching.labels == "async" and cfg.teaching.label_wait_s == 0.0

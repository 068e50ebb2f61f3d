"""The teacher as a TorchRL transform, and the policy side of teaching.

``TeacherTransform`` sits on the env (``ldpd.environment.make_env`` puts it there): on every
reset and step where teaching is on it asks the teacher about the new state of each env of the
batch and writes (``ldpd.vocab.TEACHER_KEYS``)

    ("agents", "teacher_action")     int64 [A]   (-1 where no advice)
    ("agents", "teacher_probs")      float [A, 5] (masked, renormalised, epsilon floor)
    ("agents", "teacher_valid")      bool  [A]
    ("agents", "teacher_corrected")  bool  [A]   (the Safety Checker changed the LLM's choice)

so the next policy call (and the batch the students learn from) carries it. When teaching is
off it writes the neutral values without calling anything: no LLM request after the teaching
phase. The teacher's reasoning text (for the MCAP recorder) is not tensor data: it is kept per
env and read through ``TeacherTransform.reasoning(b)``, the one channel to the recorder.

The scenes come from the backend env's per-env interface (``scenes(envs)``), so the transform
is the same on every backend; a partial reset asks the teacher about the reset envs alone.

``TeacherExecutor`` wraps the student actor for the collector. While teaching, with
``execute="teacher"`` (the paper's teacher demonstrations fill the buffer) the teacher's action
is the one executed and stored, its log-probability re-evaluated under the student; with
``execute="student"`` the student acts and the teacher's distribution only enters the KL term.
With a ``shield`` (a ``SafetyChecker``) the students' own actions go through it too (the paper
lets students use the teacher's tools while exploring).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Categorical, Unbounded
from torchrl.envs import Transform

from ldpd.schema import plain
from ldpd.teacher.expert import PROVIDER as EXPERT_PROVIDER
from ldpd.teacher.teacher import Teacher
from ldpd.teacher.vectorised import VectorisedTeacher
from ldpd.vocab import (ACTION, ACTION_LOG_PROB, ALIVE, N_ACTIONS, TEACHER_ACTION, TEACHER_KEYS,
                        TEACHER_VALID)

EXECUTE = ("teacher", "student")


class TeacherTransform(Transform):
    def __init__(self, teacher, n_agents: int):
        super().__init__(in_keys=[], out_keys=list(TEACHER_KEYS.values()))
        self.teacher = teacher
        self.n_agents = n_agents
        self.active = True
        self._last: dict | None = None
        self._reasoning: list = []

    def reasoning(self, b: int) -> list[str] | None:
        """The teacher's text for env ``b``'s present state (None: no advice)."""
        return self._reasoning[b] if b < len(self._reasoning) else None

    def _neutral(self, batch) -> dict:
        A = self.n_agents
        return {"action": torch.full((*batch, A), -1, dtype=torch.int64),
                "probs": torch.zeros((*batch, A, N_ACTIONS), dtype=torch.float32),
                "valid": torch.zeros((*batch, A), dtype=torch.bool),
                "corrected": torch.zeros((*batch, A), dtype=torch.bool)}

    def _advise(self, td: TensorDictBase, only=None) -> TensorDictBase:
        """Advice for the envs in ``only`` (all by default); the others keep the advice they
        had, so a partial reset of a batch asks the teacher about the reset envs alone."""
        batch = td.batch_size
        last = self._last
        out = ({k: v.clone() for k, v in last.items()}
               if last is not None and last["valid"].shape[:-1] == batch else self._neutral(batch))
        A = self.n_agents
        flat = {k: v.view(-1, A, *v.shape[len(batch) + 1:]) for k, v in out.items()}
        n = flat["valid"].shape[0]
        if len(self._reasoning) != n:
            self._reasoning = [None] * n
        envs = list(range(n)) if only is None else list(only)
        neutral = self._neutral(())
        for i in envs:
            self._reasoning[i] = None
            for k in flat:
                flat[k][i] = neutral[k]
        if self.active and envs:
            scenes = self.parent.base_env.scenes(envs)
            for i, d in zip(envs, self.teacher.decide_many(scenes)):
                self._reasoning[i] = list(d.reasoning)
                flat["action"][i] = torch.as_tensor(d.action, dtype=torch.int64)
                flat["probs"][i] = torch.as_tensor(d.probs, dtype=torch.float32)
                flat["valid"][i] = torch.as_tensor(d.valid, dtype=torch.bool)
                flat["corrected"][i] = torch.as_tensor(d.corrected, dtype=torch.bool)
        self._last = out
        for k, v in out.items():
            td.set(TEACHER_KEYS[k], v.to(td.device) if td.device is not None else v)
        return td

    def _reset(self, tensordict, tensordict_reset):
        only = None
        if tensordict is not None and "_reset" in tensordict.keys():
            only = tensordict.get("_reset").reshape(-1).nonzero().reshape(-1).tolist()
        return self._advise(tensordict_reset, only)

    def _step(self, tensordict, next_tensordict):
        return self._advise(next_tensordict)

    def transform_observation_spec(self, observation_spec):
        agents = observation_spec["agents"]
        A = self.n_agents
        lead = (*agents.shape[:-1], A)
        dev = observation_spec.device
        agents[TEACHER_KEYS["action"][1]] = Unbounded(shape=lead, dtype=torch.int64, device=dev)
        agents[TEACHER_KEYS["probs"][1]] = Unbounded(shape=(*lead, N_ACTIONS),
                                                     dtype=torch.float32, device=dev)
        for k in ("valid", "corrected"):
            agents[TEACHER_KEYS[k][1]] = Categorical(n=2, shape=lead, dtype=torch.bool,
                                                     device=dev)
        return observation_spec

    def stats(self) -> dict:
        return self.teacher.stats_dict()


class TeacherExecutor(TensorDictModuleBase):
    """The collector's policy while a teacher or a shield exists (see the module docstring).

    ``env`` is the backend env (its ``scenes()`` feed the shield); ``advice`` the env's
    ``TeacherTransform`` (or None)."""

    def __init__(self, actor, env, advice: TeacherTransform | None = None,
                 execute: str = "teacher", shield=None):
        super().__init__()
        if execute not in EXECUTE:
            raise ValueError(f"execute={execute!r}: allowed values are {', '.join(EXECUTE)}")
        self.actor = actor
        self.execute = execute
        self.advice = advice
        self.env = env
        self.checker = shield
        self.in_keys = list(actor.in_keys)
        self.out_keys = list(actor.out_keys)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self.actor(td)
        teaching = self.advice is not None and self.advice.active
        replace = None
        if teaching and self.execute == "teacher" and TEACHER_VALID in td.keys(True):
            valid = td.get(TEACHER_VALID) & td.get(ALIVE)
            replace = torch.where(valid, td.get(TEACHER_ACTION), td.get(ACTION))
        elif self.checker is not None:
            replace = self._shield(td)
        if replace is not None:
            td.set(ACTION, replace)
            with torch.no_grad():
                td.set(ACTION_LOG_PROB, self.actor.get_dist(td.clone(False)).log_prob(replace))
        return td

    def _shield(self, td: TensorDictBase) -> torch.Tensor:
        actions = td.get(ACTION)
        flat = actions.reshape(-1, actions.shape[-1]).cpu().clone()
        for i, scene in enumerate(self.env.scenes()):  # one per env of the batch
            res = self.checker.check(scene, flat[i].numpy())
            flat[i] = torch.as_tensor(res.actions, dtype=torch.int64)
        return flat.reshape(actions.shape).to(actions.device)


def make_teacher(teacher_cfg, safety_cfg=None, seed: int = 0):
    """The run's teacher from its ``teacher`` and ``safety`` nodes: the offline expert on arrays
    (``VectorisedTeacher``: the same decisions as its ReAct loop, tested) unless
    ``teacher.engine=react`` asks for the ReAct loop through litellm, which any other model uses."""
    settings = plain(teacher_cfg)
    engine = str(settings.pop("engine", "auto"))
    expert = str(settings.get("model", "")).split("/", 1)[0] == EXPERT_PROVIDER
    if engine == "vectorised" and not expert:
        raise ValueError(f"teacher.engine=vectorised with teacher.model={settings.get('model')}: "
                         f"only the offline expert ({EXPERT_PROVIDER}/v1) is vectorised; use "
                         "teacher.engine=react (or auto) for an LLM")
    if expert and engine in ("auto", "vectorised"):
        settings.pop("kind", None)
        return VectorisedTeacher(settings, safety=safety_cfg, seed=seed)
    return Teacher.from_config(teacher_cfg, safety_cfg, seed)

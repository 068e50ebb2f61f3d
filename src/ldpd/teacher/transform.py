"""The teacher as a TorchRL transform, and the policy side of teaching.

``TeacherTransform`` sits on the env: on every reset and step where teaching is on it asks the
teacher about the new state and writes

    ("agents", "teacher_action")     int64 [A]   (-1 where no advice)
    ("agents", "teacher_probs")      float [A, 5] (masked, renormalised, epsilon floor)
    ("agents", "teacher_valid")      bool  [A]
    ("agents", "teacher_corrected")  bool  [A]   (the Safety Checker changed the LLM's choice)

so the next policy call (and the batch the students learn from) carries it. When teaching is
off it writes the neutral values without calling anything: no LLM request after the teaching
phase.

``TeacherExecutor`` wraps the student actor for the collector. While teaching, with
``teacher.execute=teacher`` (the default: the paper's teacher demonstrations fill the buffer)
the teacher's action is the one executed and stored, its log-probability re-evaluated under the
student; with ``execute=student`` the student acts and the teacher's distribution only enters
the KL term. With ``safety_check=true`` the students' own actions go through the Safety Checker
too (the paper lets students use the teacher's tools while exploring).

The teacher needs the full scene, so it runs where the envs are: in-process (one env, or a
``SerialEnv`` of several, which ``attach_teacher`` makes instead of a ``ParallelEnv``, or the
batched backend's one ``BatchedMergeEnv``, whose env ``b`` it reads through
``BatchedEnvView(env, b)``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Categorical, Unbounded
from torchrl.envs import Transform, TransformedEnv

N_ACTIONS = 5
KEYS = {
    "action": ("agents", "teacher_action"),
    "probs": ("agents", "teacher_probs"),
    "valid": ("agents", "teacher_valid"),
    "corrected": ("agents", "teacher_corrected"),
}


class BatchedEnvView:
    """Env ``index`` of a batched env (``ldpd.sim.batched.BatchedMergeEnv``) as the teacher and
    the recorder see a single env: ``scene()`` and a settable ``teacher_reasoning``."""

    __slots__ = ("env", "index", "teacher_reasoning")

    def __init__(self, env, index: int):
        self.env, self.index = env, int(index)
        self.teacher_reasoning = None

    def scene(self):
        return self.env.scene(self.index)

    def __repr__(self) -> str:
        return f"BatchedEnvView({type(self.env).__name__}, {self.index})"


def unwrap_env(env):
    """The env under any TransformedEnv layers."""
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return env


def batched_views(env) -> list[BatchedEnvView]:
    """One view per batch index of a ``BatchedMergeEnv`` (possibly under transforms), cached on
    the env: the teacher transform, the executor and the recorder share the same objects."""
    base = unwrap_env(env)
    views = base.__dict__.get("_ldpd_env_views")
    if views is None or len(views) != base.batch_size[0]:
        views = [BatchedEnvView(base, b) for b in range(base.batch_size[0])]
        base.__dict__["_ldpd_env_views"] = views
    return views


def _sub_envs(env) -> list:
    """The per-env objects under env, in batch order: MergeTorchEnvs (unwrapping transforms and
    a SerialEnv; a SerialEnv's getattr forwards to its workers, so check for it first), or one
    ``BatchedEnvView`` per batch index of a ``BatchedMergeEnv``. Each has ``scene()`` and a
    settable ``teacher_reasoning`` (read by the recorder)."""
    from ldpd.envs.torchrl_env import MergeTorchEnv
    from ldpd.sim.batched import BatchedMergeEnv

    base = unwrap_env(env)
    if isinstance(base, MergeTorchEnv):
        return [base]
    if isinstance(base, BatchedMergeEnv):
        return batched_views(base)
    envs = base.__dict__.get("_envs")
    if envs is None:
        raise TypeError(f"the teacher needs in-process ldpd envs, got {type(base).__name__}")
    return [unwrap_env(e) for e in envs]


class TeacherTransform(Transform):
    def __init__(self, teacher, n_agents: int):
        super().__init__(in_keys=[], out_keys=list(KEYS.values()))
        self.teacher = teacher
        self.n_agents = n_agents
        self.active = True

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
        last = getattr(self, "_last", None)
        out = ({k: v.clone() for k, v in last.items()}
               if last is not None and last["valid"].shape[:-1] == batch else self._neutral(batch))
        A = self.n_agents
        flat = {k: v.view(-1, A, *v.shape[len(batch) + 1:]) for k, v in out.items()}
        envs = _sub_envs(self.parent)
        for i in range(len(envs)) if only is None else only:
            e = envs[i]
            e.teacher_reasoning = None  # read by the recorder of that env
            neutral = self._neutral(())
            for k in flat:
                flat[k][i] = neutral[k]
            if self.active:
                d = self.teacher.decide(e.scene())
                e.teacher_reasoning = list(d.reasoning)
                flat["action"][i] = torch.as_tensor(d.action, dtype=torch.int64)
                flat["probs"][i] = torch.as_tensor(d.probs, dtype=torch.float32)
                flat["valid"][i] = torch.as_tensor(d.valid, dtype=torch.bool)
                flat["corrected"][i] = torch.as_tensor(d.corrected, dtype=torch.bool)
        self._last = out
        for k, v in out.items():
            td.set(KEYS[k], v)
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
        agents[KEYS["action"][1]] = Unbounded(shape=(*agents.shape[:-1], A), dtype=torch.int64)
        agents[KEYS["probs"][1]] = Unbounded(shape=(*agents.shape[:-1], A, N_ACTIONS),
                                             dtype=torch.float32)
        for k in ("valid", "corrected"):
            agents[KEYS[k][1]] = Categorical(n=2, shape=(*agents.shape[:-1], A), dtype=torch.bool)
        return observation_spec


# Keys of the experiment's teacher config that belong to the training schedule, not to the
# Teacher itself.
SCHEDULE_KEYS = ("kind", "episodes", "lambda0", "execute", "update_epochs", "update_minibatches")


def make_teacher(teacher_cfg):
    from omegaconf import DictConfig, OmegaConf

    from .teacher import Teacher

    cfg = OmegaConf.to_container(teacher_cfg, resolve=True) if isinstance(
        teacher_cfg, DictConfig) else dict(teacher_cfg)
    return Teacher({k: v for k, v in cfg.items() if k not in SCHEDULE_KEYS})


def attach_teacher(env, teacher_cfg) -> TransformedEnv:
    """Wrap ``env`` (a MergeTorchEnv, a SerialEnv of them, or a BatchedMergeEnv, each possibly
    under transforms) with the teacher transform. A ParallelEnv is remade as a SerialEnv; a
    batched env is in-process already and kept as it is."""
    from torchrl.envs import ParallelEnv, SerialEnv

    if isinstance(env, ParallelEnv):
        # The teacher needs each env's full scene: keep the envs in this process.
        n = env.num_workers
        create = env.create_env_fn[0] if isinstance(env.create_env_fn, list) else env.create_env_fn
        env.close()
        env = SerialEnv(n, create)
    n_agents = env.observation_spec["agents", "alive"].shape[-1]
    return TransformedEnv(env, TeacherTransform(make_teacher(teacher_cfg), n_agents))


def teacher_transform(env) -> TeacherTransform | None:
    from torchrl.envs import Compose

    if not isinstance(env, TransformedEnv):
        return None
    t = env.transform
    for cand in (t if isinstance(t, Compose) else [t]):
        if isinstance(cand, TeacherTransform):
            return cand
    return None


def collect_stats(env) -> dict:
    t = teacher_transform(env)
    return t.teacher.stats_dict() if t is not None else {}


class TeacherExecutor(TensorDictModuleBase):
    """The collector's policy while a teacher exists (see the module docstring)."""

    def __init__(self, actor, teacher_cfg, env, safety_check: bool = False, n_step: int = 5):
        super().__init__()
        self.actor = actor
        self.execute = teacher_cfg.execute
        self.transform = teacher_transform(env)
        self.env = env
        self.checker = None
        if safety_check:
            from .safety_checker import SafetyChecker

            self.checker = SafetyChecker(n_step=n_step)
        self.in_keys = list(actor.in_keys)
        self.out_keys = list(actor.out_keys)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self.actor(td)
        teaching = self.transform is not None and self.transform.active
        replace = None
        if teaching and self.execute == "teacher" and KEYS["valid"] in td.keys(True):
            valid = td.get(KEYS["valid"]) & td.get(("agents", "alive"))
            replace = torch.where(valid, td.get(KEYS["action"]), td.get(("agents", "action")))
        elif self.checker is not None:
            replace = self._shield(td)
        if replace is not None:
            td.set(("agents", "action"), replace)
            with torch.no_grad():
                td.set(("agents", "action_log_prob"),
                       self.actor.get_dist(td.clone(False)).log_prob(replace))
        return td

    def _shield(self, td: TensorDictBase) -> torch.Tensor:
        actions = td.get(("agents", "action"))
        flat = actions.reshape(-1, actions.shape[-1]).cpu().clone()
        for i, sub in enumerate(_sub_envs(self.env)):  # one per env of the batch
            res = self.checker.check(sub.scene(), flat[i].numpy())
            flat[i] = torch.as_tensor(res.actions, dtype=torch.int64)
        return flat.reshape(actions.shape).to(actions.device)

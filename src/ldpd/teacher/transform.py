"""The teacher as a TorchRL transform, and the policy side of teaching.

``TeacherTransform`` sits on the env (``ldpd.environment.make_env`` puts it there): on every
reset and step where teaching is on it asks the teacher about the new state of each env of the
batch and writes (``ldpd.vocab.TEACHER_KEYS``)

    ("agents", "teacher_action")     int64 [A]   (-1 where no advice)
    ("agents", "teacher_probs")      float [A, 5] (masked, renormalised, epsilon floor)
    ("agents", "teacher_valid")      bool  [A]
    ("agents", "teacher_corrected")  bool  [A]   (the Safety Checker changed the LLM's choice)
    ("agents", "teacher_ticket")     int64 [A]   (asynchronous labels only, else -1)

so the next policy call (and the batch the students learn from) carries it. When teaching is
off it writes the neutral values without calling anything: no LLM request after the teaching
phase. The teacher's reasoning text (for the MCAP recorder) is not tensor data: it is kept per
env and read through ``TeacherTransform.reasoning(b)``, the one channel to the recorder.

With ``asynchronous=True`` (``teaching.labels=async``, only with ``execute="student"``, where
no executed action depends on the label) the step does not wait: the scenes are handed to one
background thread, the step writes ``teacher_valid=False`` and a ticket, and before the update
the trainer calls ``fill(batch, wait_s)``, which writes the labels that have arrived into the
batch. A label still missing then stays invalid (counted as ``teacher/labels_late``) and its
request is cancelled if it has not started, so a slow LLM costs labels, never collector time.
Arrival depends on timing, so such a run is not bit-for-bit repeatable unless ``wait_s`` is
long enough for every label (then it equals the synchronous run).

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

from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as wait_futures

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Categorical, Unbounded
from torchrl.envs import Transform

from ldpd.schema import plain
from ldpd.teacher.expert import PROVIDER as EXPERT_PROVIDER
from ldpd.teacher.teacher import Teacher
from ldpd.teacher.vectorised import BatchDecision, VectorisedTeacher, decide_groups, scene_batch
from ldpd.vocab import (ACTION, ACTION_LOG_PROB, ALIVE, N_ACTIONS, TEACHER_ACTION, TEACHER_KEYS,
                        TEACHER_TICKET, TEACHER_VALID)

EXECUTE = ("teacher", "student")


class TeacherTransform(Transform):
    """``teacher``: one teacher for every env of the batch, or a list of them, one per group
    of ``group_size`` envs (a population of runs in one batch, ``ldpd.population``: run g's
    teacher advises envs ``[g * group_size, (g + 1) * group_size)``, each group taught while
    its run's schedule says so, ``set_active(g, on)``)."""

    def __init__(self, teacher, n_agents: int, asynchronous: bool = False,
                 group_size: int | None = None):
        super().__init__(in_keys=[], out_keys=list(TEACHER_KEYS.values()))
        self.teachers = list(teacher) if isinstance(teacher, (list, tuple)) else [teacher]
        self.teacher = self.teachers[0]
        self.group_size = group_size
        self.n_agents = n_agents
        self._active = [t is not None for t in self.teachers]  # a run without a teacher: never
        self.asynchronous = bool(asynchronous)
        self._last: dict | None = None
        self._reasoning: list = []
        self._pool: ThreadPoolExecutor | None = None
        self._jobs: dict[int, Future] = {}  # job number -> {env: TeacherDecision}
        self._job_group: dict[int, int] = {}
        self._n_jobs = 0
        self._n_envs = 1
        self.label_counts = [{"labels_async": 0, "labels_late": 0} for _ in self.teachers]

    @property
    def active(self) -> bool:
        return any(self._active)

    @active.setter
    def active(self, on: bool) -> None:
        self._active = [bool(on) and t is not None for t in self.teachers]

    def set_active(self, group: int, on: bool) -> None:
        self._active[group] = bool(on) and self.teachers[group] is not None

    def is_active(self, group: int = 0) -> bool:
        return self._active[group]

    def _group(self, b: int) -> int:
        return 0 if self.group_size is None else b // self.group_size

    def reasoning(self, b: int) -> list[str] | None:
        """The teacher's text for env ``b``'s present state (None: no advice)."""
        return self._reasoning[b] if b < len(self._reasoning) else None

    def _neutral(self, batch) -> dict:
        A = self.n_agents
        return {"action": torch.full((*batch, A), -1, dtype=torch.int64),
                "probs": torch.zeros((*batch, A, N_ACTIONS), dtype=torch.float32),
                "valid": torch.zeros((*batch, A), dtype=torch.bool),
                "corrected": torch.zeros((*batch, A), dtype=torch.bool),
                "ticket": torch.full((*batch, A), -1, dtype=torch.int64)}

    def _advise(self, td: TensorDictBase, only=None) -> TensorDictBase:
        """Advice for the envs in ``only`` (all by default); the others keep the advice they
        had, so a partial reset of a batch asks the teacher about the reset envs alone."""
        batch = td.batch_size
        last = self._last
        A = self.n_agents
        keep = only is not None and last is not None and last["valid"].shape[:-1] == batch
        # a partial reset keeps the other envs' advice; otherwise every env starts from none
        out = {k: v.clone() for k, v in last.items()} if keep else self._neutral(batch)
        flat = {k: v.view(-1, A, *v.shape[len(batch) + 1:]) for k, v in out.items()}
        n = flat["valid"].shape[0]
        envs = list(range(n)) if only is None else list(only)
        if only is None or len(self._reasoning) != n:
            self._reasoning = [None] * n
        else:
            for i in envs:
                self._reasoning[i] = None
        if keep and envs:
            idx = torch.as_tensor(envs, dtype=torch.int64)
            for k, v in self._neutral(()).items():
                flat[k][idx] = v
        pending = []
        env = self.parent.base_env
        for g, teacher in enumerate(self.teachers):
            ask = [i for i in envs if self._active[g] and self._group(i) == g]
            if not ask:
                continue
            if self.asynchronous:
                job = self._submit(teacher, ask, env.scenes(ask))  # copies: the env steps on
                self._n_envs = n
                for i in ask:
                    flat["ticket"][i] = job * n + i
            else:
                pending.append((teacher, ask))
        for ask, decided in _decide_together(env, pending):
            if isinstance(decided, BatchDecision):  # arrays: the envs' rows at once
                rows = torch.as_tensor(ask, dtype=torch.int64)
                for k, dtype in _COLUMNS.items():
                    v = torch.from_numpy(getattr(decided, k)).to(dtype)
                    flat[k][rows, :v.shape[1]] = v
                for i, text in zip(ask, decided.reasoning):
                    self._reasoning[i] = list(text)
                continue
            for i, d in zip(ask, decided):
                self._reasoning[i] = list(d.reasoning)
                _write(flat, i, d)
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
        agents[TEACHER_KEYS["ticket"][1]] = Unbounded(shape=lead, dtype=torch.int64, device=dev)
        for k in ("valid", "corrected"):
            agents[TEACHER_KEYS[k][1]] = Categorical(n=2, shape=lead, dtype=torch.bool,
                                                     device=dev)
        return observation_spec

    def stats(self, group: int = 0) -> dict:
        """The teacher's counters (of one group's teacher in a population)."""
        if self.teachers[group] is None:
            return {}
        out = self.teachers[group].stats_dict()
        if self.asynchronous:
            counts = self.label_counts[group]
            out.update({f"teacher/{k}": float(v) for k, v in counts.items()})
            n = counts["labels_async"]
            out["teacher/labels_late_rate"] = counts["labels_late"] / n if n else 0.0
        return out

    # ------------------------------------------------------------ asynchronous labels
    def _submit(self, teacher, envs: list[int], scenes: list) -> int:
        if self._pool is None:  # one thread: jobs run in order (the Safety Checker's noise stream)
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="ldpd-labels")
        job = self._n_jobs
        self._n_jobs += 1

        def label():
            return dict(zip(envs, teacher.decide_many(scenes)))

        self._jobs[job] = self._pool.submit(label)
        self._job_group[job] = self._group(envs[0])
        return job

    def fill(self, batch: TensorDictBase, wait_s: float = 0.0) -> int:
        """Writes the asynchronous labels of ``batch``'s states that have arrived (waiting at
        most ``wait_s`` for the rest) and returns how many alive CAV labels are still missing;
        those stay ``teacher_valid=False``. A teacher's error (an LLM setup error) surfaces
        here, as it would in the step. No-op for synchronous labels."""
        if not self.asynchronous or TEACHER_TICKET not in batch.keys(True):
            return 0
        A, n = self.n_agents, self._n_envs
        ticket = batch.get(TEACHER_TICKET).reshape(-1, A)[:, 0].cpu()  # one per env-step row
        ticketed = (ticket >= 0).nonzero().reshape(-1)
        if not ticketed.numel():
            return 0
        # the rows of each ticket in one sort, not one scan of the batch per ticket
        uniq, inv = torch.unique(ticket[ticketed], return_inverse=True)
        codes = uniq.tolist()
        rows_of = torch.split(ticketed[torch.argsort(inv, stable=True)],
                              torch.bincount(inv, minlength=len(codes)).tolist())
        jobs = sorted({c // n for c in codes})
        if wait_s > 0:
            wait_futures([self._jobs[j] for j in jobs if j in self._jobs], timeout=wait_s)
        alive = batch.get(ALIVE).reshape(-1, A).cpu()
        cols = {k: batch.get(TEACHER_KEYS[k]).cpu().clone() for k in
                ("action", "probs", "valid", "corrected")}
        flat = {k: v.reshape(-1, A, *v.shape[batch.ndim + 1:]) for k, v in cols.items()}
        late = 0
        for c, rows in zip(codes, rows_of):
            job, b = divmod(c, n)
            fut = self._jobs.get(job)
            n_alive = int(alive[rows].sum())
            counts = self.label_counts[self._group(b)]
            counts["labels_async"] += n_alive
            if fut is None or not fut.done() or fut.cancelled():
                counts["labels_late"] += n_alive
                late += n_alive
                continue
            d = fut.result()[b]  # re-raises the teacher's error in the trainer's thread
            for r in rows.tolist():
                _write(flat, r, d)
        newest: dict[int, int] = {}  # per group in the batch: its newest job there
        for c in codes:
            job, b = divmod(c, n)
            newest[self._group(b)] = max(job, newest.get(self._group(b), -1))
        for j in [j for j in self._jobs if j <= newest.get(self._job_group[j], -1)]:
            self._jobs.pop(j).cancel()  # stale now: never wait for them
            self._job_group.pop(j)
        for k, v in flat.items():
            batch.set(TEACHER_KEYS[k], v.reshape(cols[k].shape).to(batch.get(TEACHER_KEYS[k]).device))
        return late

    def close(self) -> None:
        """Stops the labelling thread: queued jobs are dropped, a running one gets a few
        seconds to end (an LLM round cannot be interrupted from here)."""
        if self._pool is not None:
            running = [f for f in self._jobs.values() if not f.cancel()]
            wait_futures(running, timeout=5.0)
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
        self._jobs.clear()
        self._job_group.clear()


# the teacher columns a BatchDecision fills, with their tensor dtypes
_COLUMNS = {"action": torch.int64, "probs": torch.float32, "valid": torch.bool,
            "corrected": torch.bool}


def _write(flat: dict, i: int, d) -> None:
    """Row ``i`` of the flat [rows, A, ...] teacher columns from one scene's decision."""
    flat["action"][i] = torch.as_tensor(d.action, dtype=torch.int64)
    flat["probs"][i] = torch.as_tensor(d.probs, dtype=torch.float32)
    flat["valid"][i] = torch.as_tensor(d.valid, dtype=torch.bool)
    flat["corrected"][i] = torch.as_tensor(d.corrected, dtype=torch.bool)


def _decide_together(env, pending):
    """``(envs, decisions)`` for each ``(teacher, envs)`` of a step: the vectorised expert
    teachers of one setting (a population's runs) in one batch from the env's arrays
    (``scene_batch``, ``decide_groups``: a ``BatchDecision`` for those envs), every other
    teacher on its own from the env's scenes (a list of ``TeacherDecision``)."""
    buckets: list[list] = []
    for item in pending:
        teacher = item[0]
        for bucket in buckets:
            lead = bucket[0][0]
            if (isinstance(teacher, VectorisedTeacher) and isinstance(lead, VectorisedTeacher)
                    and lead.same_settings(teacher)):
                bucket.append(item)
                break
        else:
            buckets.append([item])
    for bucket in buckets:
        if not isinstance(bucket[0][0], VectorisedTeacher):
            teacher, ask = bucket[0]
            yield ask, teacher.decide_many(env.scenes(ask))
            continue
        sizes = [len(ask) for _, ask in bucket]
        sb = scene_batch(env, [i for _, ask in bucket for i in ask])
        decided = decide_groups([t for t, _ in bucket], sb, sizes)
        start = 0
        for (_, ask), size in zip(bucket, sizes):
            yield ask, decided.rows(slice(start, start + size))
            start += size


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

    def acts_as_actor(self) -> bool:
        """Whether this step's actions are the actor's own draws, untouched: no shield, and the
        teacher not acting now (a population then samples this run in its stacked forward)."""
        return self.checker is None and not (self.execute == "teacher" and self.advice is not None
                                             and self.advice.active)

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

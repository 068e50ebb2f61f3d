"""Recording training episodes from inside the env (a TorchRL transform).

Each env worker records its own episodes (every ``train_every``-th) to
``run_dir/mcap/train<worker>_<id>.mcap``: the collector never has to ship vehicle poses back to
the trainer, and an episode that is not recorded costs one integer increment. Training episode
k of worker w has id (w + 1) * 1 000 000 + k, so ids never clash with the evaluation episodes
(0, 1, 2, ... in the order they were played).

On the batched backend (one ``BatchedMergeEnv`` stepping B episodes) batch index b plays the
part of worker ``worker + b``: its own episode counter, its own ``RunRecorder`` (prefix
``train<worker + b>``, created on b's first reset), episodes started for the envs in a reset's
``"_reset"`` mask, and ended with env b's metrics from the done step's ``("episode", ...)``
entries (plus ``n_hv``, ``pet`` and ``all_exited``, as ``MergeEnv`` writes them).
"""

from __future__ import annotations

import numpy as np
from torchrl.envs import Transform

from ldpd.sim import xp as X


def _cpu(td):
    return td if td.device is None or td.device.type == "cpu" else td.to("cpu")


class RecordTransform(Transform):
    def __init__(self, run_dir, worker: int, train_every: int, config: dict,
                 episodes_per_file: int = 1):
        super().__init__(in_keys=[], out_keys=[])
        self.run_dir, self.worker = run_dir, worker
        self.train_every, self.config = int(train_every), config
        self.episodes_per_file = episodes_per_file
        self.recorder = None
        self.episode = -1
        self.recording = False
        # batched backend: one of each per batch index (made on the first reset)
        self.recorders: list | None = None
        self.episodes: np.ndarray | None = None
        self.recording_b: np.ndarray | None = None

    def _base(self):
        env = self.parent
        while hasattr(env, "base_env"):
            env = env.base_env
        return env

    @staticmethod
    def _is_batched(base) -> bool:
        return len(base.batch_size) > 0

    def _new_recorder(self, worker: int, road: dict):
        from .recorder import RunRecorder

        rec = RunRecorder(self.run_dir, episodes_per_file=self.episodes_per_file,
                          prefix=f"train{worker}")
        rec.start_run(self.config, road)
        return rec

    def _ensure(self):
        if self.recorder is None:
            self.recorder = self._new_recorder(self.worker, self._base().env.spec_road.to_dict())
        return self.recorder

    def _reset(self, tensordict, tensordict_reset):
        base = self._base()
        if self._is_batched(base):
            return self._reset_batched(base, tensordict, tensordict_reset)
        self.episode += 1
        rec = self._ensure()
        if self.episode % self.train_every:
            self.recording = False
            return tensordict_reset
        self.recording = rec.start_episode((self.worker + 1) * 1_000_000 + self.episode, {
            "phase": "train", "worker": self.worker, "train_episode": self.episode, "scenario": base.scenario,
            "density": base.density, "n_cav": base.env.n_cav, "n_hv": base.env.n_hv})
        return tensordict_reset

    def _step(self, tensordict, next_tensordict):
        if self.recording_b is not None:
            return self._step_batched(tensordict, next_tensordict)
        if not self.recording:
            return next_tensordict
        from ldpd.evaluation import make_frame

        base = self._base()
        # the teacher's text for the state this action was chosen in (TeacherTransform sets it)
        self.recorder.log_step(make_frame(base.scene(), tensordict,
                                          next_tensordict.get(("agents", "reward")),
                                          getattr(base, "teacher_reasoning", None)))
        if bool(next_tensordict.get("done")):
            self.recorder.end_episode(dict(base.last_info.get("episode", {})))
            self.recording = False
        return next_tensordict

    # ------------------------------------------------------------------ batched backend
    def _reset_batched(self, base, tensordict, tensordict_reset):
        B = base.batch_size[0]
        if self.recorders is None:
            self.recorders = [None] * B
            self.episodes = np.full(B, -1, dtype=np.int64)
            self.recording_b = np.zeros(B, dtype=bool)
        envs = range(B)
        if tensordict is not None and "_reset" in tensordict.keys():
            envs = tensordict.get("_reset").reshape(-1).nonzero().reshape(-1).tolist()
        road = counts = None
        for b in envs:
            self.episodes[b] += 1
            k = int(self.episodes[b])
            w = self.worker + b
            if self.recorders[b] is None:
                road = road or base.spec_road.to_dict()
                self.recorders[b] = self._new_recorder(w, road)
            if k % self.train_every:
                self.recording_b[b] = False
                continue
            if counts is None:  # once per reset (under env.workers each is a message)
                counts = (X.to_numpy(base.n_cav), X.to_numpy(base.n_hv))
            self.recording_b[b] = self.recorders[b].start_episode((w + 1) * 1_000_000 + k, {
                "phase": "train", "worker": w, "train_episode": k, "scenario": base.scenario,
                "density": base.density, "n_cav": int(counts[0][b]), "n_hv": int(counts[1][b])})
        return tensordict_reset

    def _step_batched(self, tensordict, next_tensordict):
        if not self.recording_b.any():
            return next_tensordict
        from ldpd.evaluation import make_frame
        from ldpd.teacher.transform import batched_views

        base = self._base()
        views = batched_views(base)
        td, nxt = _cpu(tensordict), _cpu(next_tensordict)
        reward = nxt.get(("agents", "reward"))
        done = nxt.get("done").reshape(-1)
        envs = np.flatnonzero(self.recording_b).tolist()
        for b, scene in zip(envs, base.scenes(envs)):  # one message per worker (env.workers)
            rec = self.recorders[b]
            # the teacher's text for the state this action was chosen in (TeacherTransform)
            rec.log_step(make_frame(scene, td[b], reward[b], views[b].teacher_reasoning))
            if bool(done[b]):
                rec.end_episode(self._metrics(base, b, nxt.get("episode")))
                self.recording_b[b] = False
        return next_tensordict

    @staticmethod
    def _metrics(base, b: int, ep) -> dict:
        """Env b's end-of-episode metrics, with MergeEnv's names and types (last_info)."""
        m = {k: float(ep.get(k)[b]) for k in ep.keys()}
        for k in ("success", "collision"):
            if k in m:
                m[k] = bool(m[k])
        for k in ("n_cav", "steps"):
            if k in m:
                m[k] = int(round(m[k]))
        n_cav = m["n_cav"]
        m["n_hv"] = int(X.to_numpy(base.n_hv)[b])
        m["pet"] = [float(p) for p in base.episode_pets(b)]
        m["all_exited"] = bool(X.to_numpy(base.exited[b])[:n_cav].all())
        return m

    def close(self):
        if self.recorder is not None:
            self.recorder.close()
            self.recorder = None
        for b, rec in enumerate(self.recorders or []):
            if rec is not None:
                rec.close()
                self.recorders[b] = None

"""Recording training episodes from inside the env (a TorchRL transform).

Each env worker records its own episodes (every ``train_every``-th) to
``run_dir/mcap/train<worker>_<id>.mcap``: the collector never has to ship vehicle poses back to
the trainer, and an episode that is not recorded costs one integer increment. Training episode
k of worker w has id (w + 1) * 1 000 000 + k, so ids never clash with the evaluation episodes
(0, 1, 2, ... in the order they were played).
"""

from __future__ import annotations

from torchrl.envs import Transform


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

    def _base(self):
        env = self.parent
        while hasattr(env, "base_env"):
            env = env.base_env
        return env

    def _ensure(self):
        if self.recorder is None:
            from .recorder import RunRecorder

            self.recorder = RunRecorder(self.run_dir, episodes_per_file=self.episodes_per_file,
                                        prefix=f"train{self.worker}")
            self.recorder.start_run(self.config, self._base().env.spec_road.to_dict())
        return self.recorder

    def _reset(self, tensordict, tensordict_reset):
        self.episode += 1
        base = self._base()
        rec = self._ensure()
        if self.episode % self.train_every:
            self.recording = False
            return tensordict_reset
        self.recording = rec.start_episode((self.worker + 1) * 1_000_000 + self.episode, {
            "phase": "train", "worker": self.worker, "train_episode": self.episode, "scenario": base.scenario,
            "density": base.density, "n_cav": base.env.n_cav, "n_hv": base.env.n_hv})
        return tensordict_reset

    def _step(self, tensordict, next_tensordict):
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

    def close(self):
        if self.recorder is not None:
            self.recorder.close()
            self.recorder = None

"""Recording training episodes from the env (a TorchRL transform), the same on every backend.

Env ``b`` of the batch (a highway worker, or batch index b of the batched backend; the single
env of a one-env run is env 0) records every ``train_every``-th of its episodes to
``run_dir/mcap/train<b>_<id>.mcap`` with its own ``RunRecorder`` (made on its first reset).
Training episode k of env b has id (b + 1) * 1 000 000 + k, so ids never clash with the
evaluation episodes (0, 1, 2, ... in the order they were played). An episode that is not
recorded costs one integer increment per reset.

The transform reads the backend env's per-env interface (``scenes(envs)``, ``counts(envs)``,
``episode_end(b)``, ``spec_road``, ``scenario``, ``density``) and the teacher's text for the
state each action was chosen in from ``reasoning(b)`` (``TeacherTransform.reasoning``, wired
by ``ldpd.environment.make_env``).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from torchrl.envs import Transform

from ldpd.vocab import DONE, REWARD

from .frames import make_frame
from .recorder import RunRecorder


_CLOSED = object()  # the recorder slot of a finished population run's env


def _cpu(td):
    return td if td.device is None or td.device.type == "cpu" else td.to("cpu")


class RecordTransform(Transform):
    """``run_dir`` and ``config``: one run's, or lists of them, one per group of
    ``group_size`` envs (a population of runs in one batch): env b then records into its
    run's directory as that run's env ``b % group_size``, exactly as the run alone would."""

    def __init__(self, run_dir, train_every: int, config: dict, episodes_per_file: int = 1,
                 reasoning: Callable[[int], list[str] | None] | None = None,
                 group_size: int | None = None):
        super().__init__(in_keys=[], out_keys=[])
        self.run_dir = run_dir
        self.group_size = group_size
        self.train_every, self.config = int(train_every), config
        self.episodes_per_file = episodes_per_file
        self.reasoning = reasoning
        # one of each per env of the batch (made on the first reset)
        self.recorders: list | None = None
        self.episodes: np.ndarray | None = None
        self.recording: np.ndarray | None = None

    def _base(self):
        return self.parent.base_env

    def _local(self, b: int) -> tuple[int, int]:
        """(group, the env's index in its run) of env ``b`` of the batch."""
        return (0, b) if self.group_size is None else divmod(b, self.group_size)

    def _new_recorder(self, b: int, road: dict) -> RunRecorder:
        g, lb = self._local(b)
        grouped = self.group_size is not None
        rec = RunRecorder(self.run_dir[g] if grouped else self.run_dir,
                          episodes_per_file=self.episodes_per_file, prefix=f"train{lb}")
        rec.start_run(self.config[g] if grouped else self.config, road)
        return rec

    def _reset(self, tensordict, tensordict_reset):
        base = self._base()
        B = base.num_envs
        if self.recorders is None:
            self.recorders = [None] * B
            self.episodes = np.full(B, -1, dtype=np.int64)
            self.recording = np.zeros(B, dtype=bool)
        envs = range(B)
        if tensordict is not None and "_reset" in tensordict.keys():
            envs = tensordict.get("_reset").reshape(-1).nonzero().reshape(-1).tolist()
        road = counts = None
        for b in envs:
            if self.recorders[b] is _CLOSED:
                continue
            self.episodes[b] += 1
            k = int(self.episodes[b])
            if self.recorders[b] is None:
                road = road or base.spec_road.to_dict()
                self.recorders[b] = self._new_recorder(b, road)
            if k % self.train_every:
                self.recording[b] = False
                continue
            if counts is None:  # once per reset (under env.workers each is a message)
                counts = base.counts()
            lb = self._local(b)[1]
            self.recording[b] = self.recorders[b].start_episode((lb + 1) * 1_000_000 + k, {
                "phase": "train", "worker": lb, "train_episode": k, "scenario": base.scenario,
                "density": base.density, "n_cav": int(counts[0][b]), "n_hv": int(counts[1][b])})
        return tensordict_reset

    def _step(self, tensordict, next_tensordict):
        if self.recording is None or not self.recording.any():
            return next_tensordict
        base = self._base()
        td, nxt = _cpu(tensordict).reshape(-1), _cpu(next_tensordict).reshape(-1)
        reward = nxt.get(REWARD)
        done = nxt.get(DONE).reshape(-1)
        envs = np.flatnonzero(self.recording).tolist()
        for b, scene in zip(envs, base.scenes(envs)):  # one message per worker (env.workers)
            rec = self.recorders[b]
            text = self.reasoning(b) if self.reasoning is not None else None
            rec.log_step(make_frame(scene, td[b], reward[b], text))
            if bool(done[b]):
                rec.end_episode(base.episode_end(b))
                self.recording[b] = False
        return next_tensordict

    def close_group(self, group: int) -> None:
        """Run ``group`` of a population has finished: close its recorders now (an episode in
        progress stays incomplete, as when the run alone closes its env) and record no more
        of its envs, though the population's env goes on stepping them."""
        size = self.group_size
        if size is None or self.recorders is None:
            return
        for b in range(group * size, (group + 1) * size):
            if self.recorders[b] is not None:
                self.recorders[b].close()
            self.recorders[b] = _CLOSED
            self.recording[b] = False

    def close(self):
        for b, rec in enumerate(self.recorders or []):
            if rec is not None and rec is not _CLOSED:
                rec.close()
                self.recorders[b] = None

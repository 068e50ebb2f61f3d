"""The batched backend over several CPU cores: ``env.workers=W`` (``env.backend=batched``).

``WorkerBatchedEnv`` is one TorchRL env of batch ``[B]`` with the keys, specs and per-env
interface of :class:`~ldpd.sim.batched.BatchedMergeEnv` (both derive from
:class:`~ldpd.sim.batched.BatchedEnvBase`: ``scenes(envs)``, ``counts(envs)``,
``episode_end(b)``, ``episode_pets(b)``, ``sim_state(b)``, ``load_state(b, ...)``, ``n_cav``, ...),
but its ``B`` episodes are stepped by ``W`` forked worker processes, worker ``w`` owning envs
``[o_w, o_w + n_w)`` as a ``BatchedMergeEnv(num_envs=n_w, env_offset=o_w)``. The seed scheme uses
the global env index, so the episodes are the same for every ``W`` (tested). The array-level
API (``step_arrays``, ``observation``, ...) exists only inside the workers.

Why not TorchRL's ``ParallelEnv`` of batched envs: its batch would be ``[W, B / W]`` instead of
``[B]``, and its per-step tensordict traffic made two workers slower than one process here (12k
vs 14k decisions/s at B=1024). Here the parent writes the actions into a shared array, sends
one short message per worker, and the workers write observations, masks, state, rewards and
episode metrics into shared arrays: two independent processes at B=512 step 32k decisions/s
together on this 2-core CPU, against 14k for one process at B=1024.

Everything else (scenes for the teacher or the recorder, counts, end-of-episode metrics, PET
values, loading a state) is a call to the workers that own the envs, one message per worker. A
worker's exception comes back as a ``RuntimeError`` naming the worker and the call.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import traceback
from collections.abc import Sequence
from types import SimpleNamespace

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from ldpd.envs import config as C
from ldpd.envs.config import STATE_FEATURES
from ldpd.envs.scene import Scene
from ldpd.vocab import (ACTION, ACTION_MASK, AGENTS, ALIVE, DONE, EPISODE, EPISODE_KEYS,
                        N_ACTIONS, OBSERVATION, REGIONAL_REWARD, REWARD, STATE, TERMINATED,
                        TRUNCATED)

from . import physics as P
from . import xp as X
from .batched import BatchedEnvBase, BatchedMergeEnv, check_num_envs, new_seed

# BatchedMergeEnv's array-level API: it needs the simulation state, which the workers hold.
_IN_WORKERS = frozenset({"st", "xp", "step_arrays", "observation", "action_masks",
                         "global_state", "rewards"})

_BUFFERS = {  # name -> (dtype, trailing shape from (A, K, F, S))
    "action": (np.int64, lambda A, K, F, S: (A,)),
    "observation": (np.float32, lambda A, K, F, S: (A, K, F)),
    "action_mask": (np.bool_, lambda A, K, F, S: (A, N_ACTIONS)),
    "alive": (np.bool_, lambda A, K, F, S: (A,)),
    "state": (np.float32, lambda A, K, F, S: (S, len(STATE_FEATURES))),
    "reward": (np.float32, lambda A, K, F, S: (A,)),
    "regional_reward": (np.float32, lambda A, K, F, S: (A,)),  # with regional_reward only
    "terminated": (np.bool_, lambda A, K, F, S: ()),
    "truncated": (np.bool_, lambda A, K, F, S: ()),
    "done": (np.bool_, lambda A, K, F, S: ()),
    "episode": (np.float64, lambda A, K, F, S: (len(EPISODE_KEYS),)),
}


def _shared(ctx, dtype, shape) -> np.ndarray:
    n = int(np.prod(shape)) * np.dtype(dtype).itemsize
    raw = ctx.RawArray("b", max(n, 1))
    return np.frombuffer(raw, dtype=dtype, count=int(np.prod(shape))).reshape(shape)


def _worker(conn, config, n, offset, seed, pet, bufs):
    # Ctrl-C reaches the whole process group: let the parent handle it (and close us).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    sl = slice(offset, offset + n)
    try:
        env = BatchedMergeEnv(config, num_envs=n, seed=seed, pet=pet, env_offset=offset)
    except Exception as e:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return

    def publish(out=None, envs=None):
        """Write the outputs to the shared arrays: all of this worker's envs, or after a
        partial reset only the reset envs (the others' rows are still those of the last step)."""
        if envs is None:
            bufs["observation"][sl] = env.observation()
            bufs["action_mask"][sl] = env.action_masks()
            bufs["state"][sl] = env.global_state()
        elif len(envs):
            rows = offset + np.asarray(envs)
            bufs["observation"][rows] = env.observation(envs)
            bufs["action_mask"][rows] = env.action_masks(envs)
            bufs["state"][rows] = env.global_state(envs)
        bufs["alive"][sl] = env.alive
        if out is None:
            for k in ("reward", "regional_reward", "terminated", "truncated", "done", "episode"):
                bufs[k][sl] = 0
        else:
            bufs["reward"][sl] = out["rewards"]
            if "regional_rewards" in out:
                bufs["regional_reward"][sl] = out["regional_rewards"]
            for k in ("terminated", "truncated", "done"):
                bufs[k][sl] = out[k]
            bufs["episode"][sl] = np.stack([out["episode"][k] for k in EPISODE_KEYS], axis=1)

    publish()
    current = True  # the shared arrays hold the outputs of the present state
    conn.send(("ok", None))
    while True:
        try:
            cmd, arg = conn.recv()
        except EOFError:  # the parent has gone
            return
        try:
            if cmd == "step":
                publish(env.step_arrays(bufs["action"][sl].copy()))
                current = True
                res = None
            elif cmd == "reset":
                envs, seeds = arg
                env._reset_envs(envs, seeds)
                publish(envs=envs if current else None)
                current = True
                res = None
            elif cmd == "seed":
                env._set_seed(arg)
                res = None
            elif cmd == "call":
                name, args = arg
                res = getattr(env, name)(*args)
                current &= name != "load_state"  # its env's rows are stale until published
            elif cmd == "get":
                res = getattr(env, arg)
            elif cmd == "close":
                conn.send(("ok", None))
                return
            else:
                raise ValueError(f"unknown command {cmd!r}")
            conn.send(("ok", res))
        except Exception as e:  # noqa: BLE001 - reported to the parent, which raises it
            conn.send(("error", f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=4)}"))


class WorkerBatchedEnv(BatchedEnvBase):
    """``BatchedMergeEnv``'s TorchRL and per-env interface (:class:`BatchedEnvBase`) with the
    episodes stepped in ``workers`` processes; the simulation state lives in the workers.

    Per-env interface (what the teacher and the recorder use), one message per worker that
    owns some of the envs asked for: ``scenes(envs=None) -> list[Scene]`` (None: all, in batch
    order), ``scene(b)``, ``counts(envs=None) -> (n_cav, n_hv)``, ``episode_end(b,
    episode_td=None) -> dict`` (MergeEnv's ``info["episode"]`` names and types),
    ``episode_pets(b)``, ``sim_state(b)``, ``load_state(b, state, n_cav=None)``. The per-env
    arrays ``n_cav``, ``n_hv``, ``steps``, ``exited``, ``last_seed``, ``counter`` are fetched
    from the workers on each access; ``alive`` is the last step's.
    """

    def __init__(self, config: dict | None = None, num_envs: int = 2, workers: int = 2,
                 seed: int | None = None, device: str | torch.device = "cpu", pet: bool = True):
        check_num_envs(num_envs)
        if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= num_envs:
            raise C.ConfigError(f"workers={workers!r}: expected an integer in 1..num_envs "
                                f"({num_envs})")
        if torch.device(device).type != "cpu":
            raise C.ConfigError(f"workers={workers} runs on the CPU; device={str(device)!r} "
                                "takes one process (workers=1)")
        super().__init__(config, num_envs, device, seed, pet)
        cfg, B, A, S, K = self.cfg, self.B, self.n_agents, self.n_state, self.k_obs
        self.n_workers = W = workers
        sizes = [len(a) for a in np.array_split(np.arange(B), W)]
        self.offsets = np.cumsum([0] + sizes)
        self._owner = np.repeat(np.arange(W), sizes)
        ctx = mp.get_context("fork")
        F = len(C.obs_features(cfg))
        self._bufs = {k: _shared(ctx, dt, (B, *shape(A, K, F, S)))
                      for k, (dt, shape) in _BUFFERS.items()}
        self._conns, self._procs = [], []
        for w in range(W):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker, args=(child, cfg, sizes[w], int(self.offsets[w]),
                                                  self._seed, self.pet, self._bufs), daemon=True)
            p.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(p)
        self._gather(range(W), "start")

    def __getattr__(self, name):
        if name in _IN_WORKERS:
            raise AttributeError(
                f"WorkerBatchedEnv has no {name!r}: the simulation state lives in the workers; "
                "use the TorchRL interface (reset/step) or the per-env interface (scenes, "
                "counts, episode_end, sim_state)")
        return super().__getattr__(name)

    # ------------------------------------------------------------------ messaging
    def _gather(self, workers, what: str) -> list:
        out = []
        for w in workers:
            try:
                status, res = self._conns[w].recv()
            except EOFError:
                raise RuntimeError(f"batched worker {w} died during {what} (exit code "
                                   f"{self._procs[w].exitcode})") from None
            if status != "ok":
                raise RuntimeError(f"batched worker {w} failed during {what}: {res}")
            out.append(res)
        return out

    def _send(self, workers, cmd: str, args=None, what: str | None = None) -> list:
        """Send (cmd, args) to each worker (``args(w)`` when callable), then wait for all."""
        workers = list(workers)
        for w in workers:
            try:
                self._conns[w].send((cmd, args(w) if callable(args) else args))
            except (BrokenPipeError, ConnectionResetError, OSError):
                self._procs[w].join(timeout=1)
                raise RuntimeError(f"batched worker {w} died during {what or cmd} (exit code "
                                   f"{self._procs[w].exitcode})") from None
        return self._gather(workers, what or cmd)

    def _call(self, b: int, name: str, *args):
        """``name(local b, *args)`` on the worker that owns env b."""
        b = int(self.env_indices([b])[0])
        w = int(self._owner[b])
        local = b - int(self.offsets[w])
        return self._send([w], "call", (name, (local, *args)), what=f"{name}({b})")[0]

    def _by_worker(self, envs, name: str):
        """``name(local envs)`` on every worker that owns some of envs, one message each.
        Returns (envs as an array, each env's worker, {worker: its result})."""
        envs = self.env_indices(envs)
        owner = self._owner[envs]
        workers = sorted(set(owner.tolist()))
        res = self._send(workers, "call", lambda w: (
            name, ((envs[owner == w] - int(self.offsets[w])).tolist(),)), what=name)
        return envs, owner, dict(zip(workers, res))

    def _cat(self, attr: str) -> np.ndarray:
        return np.concatenate(self._send(range(self.n_workers), "get", attr))

    # ------------------------------------------------------------------ per-env interface
    def scenes(self, envs: Sequence[int] | None = None) -> list[Scene]:
        envs, owner, res = self._by_worker(envs, "scenes")
        it = {w: iter(r) for w, r in res.items()}
        return [next(it[w]) for w in owner.tolist()]

    def counts(self, envs: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        envs, owner, res = self._by_worker(envs, "counts")
        n_cav, n_hv = np.zeros(envs.size, dtype=np.int64), np.zeros(envs.size, dtype=np.int64)
        for w, (c, h) in res.items():
            n_cav[owner == w], n_hv[owner == w] = c, h
        return n_cav, n_hv

    def _episode_end(self, b: int) -> dict:
        return self._call(b, "episode_end")

    def load_state(self, b: int, state, n_cav: int | None = None) -> None:
        # Its arrays only: a SimState holds its array module, which does not pickle.
        arrays = {k: X.to_numpy(getattr(state, k)) for k in P._ARRAYS}
        self._call(b, "load_state", SimpleNamespace(n=state.n, **arrays), n_cav)

    def episode_pets(self, b: int) -> list[float]:
        return self._call(b, "episode_pets")

    n_cav = property(lambda self: self._cat("n_cav"))
    n_hv = property(lambda self: self._cat("n_hv"))
    steps = property(lambda self: self._cat("steps"))
    exited = property(lambda self: self._cat("exited"))
    last_seed = property(lambda self: self._cat("last_seed"))
    counter = property(lambda self: self._cat("counter"))

    @property
    def alive(self):
        return self._bufs["alive"].copy()

    # ------------------------------------------------------------------ TorchRL
    def _set_seed(self, seed: int | None):
        self._seed = new_seed(seed)
        self._send(range(self.n_workers), "seed", self._seed)

    def _td(self, stepped: bool) -> TensorDict:
        B, A, d = self.B, self.n_agents, self.device
        b = self._bufs

        def t(name):
            return torch.from_numpy(b[name].copy())

        agents = {OBSERVATION[1]: t("observation"), ACTION_MASK[1]: t("action_mask"),
                  ALIVE[1]: t("alive")}
        if stepped:
            agents[REWARD[1]] = t("reward").unsqueeze(-1)
            if self.cfg["regional_reward"]:
                agents[REGIONAL_REWARD[1]] = t("regional_reward").unsqueeze(-1)
        ep = t("episode").to(torch.float32)
        td = TensorDict(
            {AGENTS: TensorDict(agents, batch_size=[B, A], device=d),
             STATE: t("state"),
             EPISODE: TensorDict({k: ep[:, i:i + 1].clone() for i, k in enumerate(EPISODE_KEYS)},
                                 batch_size=[B], device=d)},
            batch_size=[B], device=d)
        for k in (DONE, TERMINATED, TRUNCATED):
            td.set(k, t(k).reshape(B, 1) if stepped else torch.zeros(B, 1, dtype=torch.bool))
        return td

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        envs, seeds = self._reset_request(tensordict)
        workers = sorted(set(self._owner[envs].tolist()))

        def args(w):  # the worker's envs (local indices) and their seeds
            mine = (envs >= self.offsets[w]) & (envs < self.offsets[w + 1])
            return envs[mine] - int(self.offsets[w]), None if seeds is None else seeds[mine]

        self._send(workers, "reset", args)
        return self._td(stepped=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        act = tensordict.get(ACTION)
        self._bufs["action"][:] = act.detach().cpu().numpy().astype(np.int64).reshape(
            self.B, self.n_agents)
        self._send(range(self.n_workers), "step")
        return self._td(stepped=True)

    def close(self, *, raise_if_closed: bool = True):
        for w, conn in enumerate(getattr(self, "_conns", [])):
            try:
                if self._procs[w].is_alive():
                    conn.send(("close", None))
                    conn.recv()
            except (EOFError, OSError, BrokenPipeError):
                pass
            conn.close()
        for p in getattr(self, "_procs", []):
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
        self._conns, self._procs = [], []
        super().close(raise_if_closed=raise_if_closed)

"""The ramp-merge env as a TorchRL ``EnvBase`` with an ``"agents"`` group.

Keys (A = agent slots, the density's maximum CAV count; K x F observation; S x 8 state):

    ("agents", "observation")  float32 [A, K, F]     ("agents", "action")  int64 [A]
    ("agents", "action_mask")  bool    [A, 5]        ("agents", "reward")  float32 [A, 1]
    ("agents", "alive")        bool    [A]           "state"              float32 [S, 8]
    "done" / "terminated" / "truncated"  bool [1]    (root only: a per-agent done would trigger
                                                      TorchRL's partial-reset path)
    ("episode", name) float32 [1] for reward, success, collision, avg_speed, avg_pet, n_cav,
    steps: the finished episode's metrics, set on the step where done is True (0 elsewhere).

A reset draws the episode seed from the env's own generator (``set_seed``), unless the reset
tensordict carries ``"episode_seed"`` (evaluation on a fixed seed list does that).
"""

from __future__ import annotations

import numpy as np
import torch

from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from . import config as C
from .merge import N_ACTIONS, STATE_FEATURES, MergeEnv

EPISODE_KEYS = ("reward", "success", "collision", "avg_speed", "avg_pet", "n_cav", "steps")


class MergeTorchEnv(EnvBase):
    batch_locked = True

    def __init__(self, config: dict | None = None, device: str | torch.device = "cpu",
                 render_mode: str | None = None):
        super().__init__(device=device, batch_size=torch.Size([]))
        self.env = MergeEnv(config=config, render_mode=render_mode)
        cfg = self.env.cfg
        self.n_agents = self.env.n_slots
        k, f = self.env.observation_space.shape[1:]
        A = self.n_agents
        self.observation_spec = Composite(
            agents=Composite(
                observation=Unbounded(shape=(A, k, f), dtype=torch.float32, device=device),
                action_mask=Binary(n=N_ACTIONS, shape=(A, N_ACTIONS), dtype=torch.bool, device=device),
                alive=Categorical(n=2, shape=(A,), dtype=torch.bool, device=device),
                shape=(A,), device=device),
            state=Unbounded(shape=(self.env.n_state, len(STATE_FEATURES)), dtype=torch.float32,
                            device=device),
            episode=Composite({k_: Unbounded(shape=(1,), dtype=torch.float32, device=device)
                               for k_ in EPISODE_KEYS}, device=device),
            device=device)
        self.action_spec = Composite(
            agents=Composite(action=Categorical(n=N_ACTIONS, shape=(A,), dtype=torch.int64,
                                                device=device), shape=(A,), device=device),
            device=device)
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded(shape=(A, 1), dtype=torch.float32, device=device),
                             shape=(A,), device=device), device=device)
        self.done_spec = Composite(
            done=Categorical(n=2, shape=(1,), dtype=torch.bool, device=device),
            terminated=Categorical(n=2, shape=(1,), dtype=torch.bool, device=device),
            truncated=Categorical(n=2, shape=(1,), dtype=torch.bool, device=device),
            device=device)
        self._rng = np.random.default_rng()
        self.scenario, self.density = cfg["scenario"], cfg["density"]
        self.last_info: dict = {}

    # ------------------------------------------------------------------
    def _set_seed(self, seed: int | None):
        self._rng = np.random.default_rng(seed)

    def _obs_td(self, obs: np.ndarray, info: dict, reward: np.ndarray | None = None) -> TensorDict:
        agents = {
            "observation": torch.from_numpy(obs),
            "action_mask": torch.from_numpy(info["action_mask"]),
            "alive": torch.from_numpy(info["alive"]),
        }
        if reward is not None:
            agents["reward"] = torch.from_numpy(reward).unsqueeze(-1)
        return TensorDict(
            {"agents": TensorDict(agents, batch_size=[self.n_agents]),
             "state": torch.from_numpy(info["state"]),
             "episode": self._episode_td(info)},
            batch_size=[])

    def _episode_td(self, info: dict) -> TensorDict:
        ep = info.get("episode")
        vals = {k: torch.zeros(1, dtype=torch.float32) for k in EPISODE_KEYS}
        if ep is not None:
            for k in EPISODE_KEYS:
                vals[k] = torch.tensor([float(ep[k])], dtype=torch.float32)
        return TensorDict(vals, batch_size=[])

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        seed = None
        if tensordict is not None and "episode_seed" in tensordict.keys():
            seed = int(tensordict.get("episode_seed").reshape(-1)[0])
        if seed is None:
            seed = int(self._rng.integers(0, 2**31 - 1))
        obs, info = self.env.reset(seed=seed)
        self.last_info = info
        td = self._obs_td(obs, info)
        for key in ("done", "terminated", "truncated"):
            td.set(key, torch.zeros(1, dtype=torch.bool))
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(("agents", "action")).detach().cpu().numpy().astype(np.int64)
        obs, _team, terminated, truncated, info = self.env.step(action)
        self.last_info = info
        td = self._obs_td(obs, info, reward=info["agent_rewards"])
        td.set("terminated", torch.tensor([terminated]))
        td.set("truncated", torch.tensor([truncated]))
        td.set("done", torch.tensor([terminated or truncated]))
        return td

    # ------------------------------------------------------------------ conveniences
    def scene(self):
        return self.env.scene()

    def render(self):
        return self.env.render()


def make_env(scenario: int = 1, density: str = "easy", num_envs: int = 1, seed: int | None = None,
             parallel: bool = True, device: str = "cpu", render_mode: str | None = None,
             record: dict | None = None, workers: int = 1, **config_overrides):
    """The TorchRL env the students train on: one ``MergeTorchEnv``, or ``num_envs`` of them in a
    ``ParallelEnv`` (worker processes) or ``SerialEnv`` (``parallel=False``).

    ``record={"run_dir", "train_every", "config"}`` records every ``train_every``-th episode of
    each env to MCAP from inside the env (``ldpd.record.transform``); on the batched backend
    (``backend="batched"``: one ``BatchedMergeEnv`` of ``num_envs`` episodes) batch index b
    records as worker b does on the highway backend). ``workers=W`` steps a batched env's
    episodes in W processes (``ldpd.sim.workers``): the same episodes, more cores."""
    backend = config_overrides.pop("backend", "highway")
    if backend not in ("highway", "batched"):
        raise C.ConfigError(f"backend={backend!r}: allowed values are highway, batched")
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise C.ConfigError(f"num_envs={num_envs!r}: expected a positive integer")
    config = {"scenario": scenario, "density": density, **config_overrides}
    C.validate_config(config)  # fail here, in the caller's process, not inside a worker
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise C.ConfigError(f"workers={workers!r}: expected a positive integer")
    if workers > 1 and backend != "batched":
        raise C.ConfigError(f"workers={workers} splits the batched backend over processes; "
                            "with backend=highway use num_envs and parallel")
    if backend == "batched":  # one env object stepping num_envs episodes (ldpd.sim.batched)
        if workers > 1:  # ... in `workers` processes (ldpd.sim.workers)
            from ldpd.sim.workers import WorkerBatchedEnv

            env = WorkerBatchedEnv(config, num_envs=num_envs, workers=workers, device=device,
                                   seed=seed)
        else:
            from ldpd.sim.batched import BatchedMergeEnv

            env = BatchedMergeEnv(config, num_envs=num_envs, device=device, seed=seed)
        if record and record.get("train_every"):  # batch index b records as worker b
            from torchrl.envs import TransformedEnv

            from ldpd.record.transform import RecordTransform

            env = TransformedEnv(env, RecordTransform(
                record["run_dir"], 0, record["train_every"], record.get("config", {}),
                record.get("episodes_per_file", 1)))
        return env

    def creator(worker: int):
        def create():
            env = MergeTorchEnv(config, device=device, render_mode=render_mode)
            if record and record.get("train_every"):
                from torchrl.envs import TransformedEnv

                from ldpd.record.transform import RecordTransform

                env = TransformedEnv(env, RecordTransform(
                    record["run_dir"], worker, record["train_every"], record.get("config", {}),
                    record.get("episodes_per_file", 1)))
            return env

        return create

    if num_envs == 1:
        env = creator(0)()
    else:
        from torchrl.envs import ParallelEnv, SerialEnv

        cls = ParallelEnv if parallel else SerialEnv
        kwargs = {"mp_start_method": "fork"} if parallel else {}
        env = cls(num_envs, [creator(i) for i in range(num_envs)], **kwargs)
    if seed is not None:
        env.set_seed(seed)
    return env

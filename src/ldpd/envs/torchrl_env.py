"""The ramp-merge env as a TorchRL ``EnvBase`` with an ``"agents"`` group.

Keys (A = agent slots, the density's maximum CAV count; K x F observation; S x 8 state):

    ("agents", "observation")  float32 [A, K, F]     ("agents", "action")  int64 [A]
    ("agents", "action_mask")  bool    [A, 5]        ("agents", "reward")  float32 [A, 1]
    ("agents", "alive")        bool    [A]           "state"              float32 [S, 8]
    "done" / "terminated" / "truncated"  bool [1]    (root only: a per-agent done would trigger
                                                      TorchRL's partial-reset path)
    ("episode", name) float32 [1] for reward, success, collision, avg_speed, avg_pet, n_cav,
    steps: the finished episode's metrics, set on the step where done is True (0 elsewhere).

The batched backend's envs (``ldpd.sim``) have the same keys with a leading batch dimension:
:func:`merge_specs` builds the specs of all of them, and :class:`MergeEnvBase` is their common
base (config-derived attributes, specs, the per-env interface the teacher and recorder use).

A reset draws the episode seed from the env's own generator (``set_seed``), unless the reset
tensordict carries ``"episode_seed"`` (evaluation on a fixed seed list does that).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ldpd.vocab import (ACTION, ACTION_MASK, AGENTS, ALIVE, DONE, EPISODE, EPISODE_KEYS,
                        EPISODE_SEED, N_ACTIONS, OBSERVATION, REGIONAL_REWARD, REWARD, STATE,
                        TERMINATED, TRUNCATED)

from . import config as C
from .config import OBS_FEATURES, STATE_FEATURES
from .metrics import episode_metrics
from .road import RoadSpec
from .scene import Scene


def merge_specs(batch_shape, n_agents: int, k_obs: int, n_state: int,
                device: str | torch.device = "cpu", regional: bool = False,
                n_features: int = len(OBS_FEATURES)) -> dict[str, Composite]:
    """The TorchRL specs of an ldpd env of batch ``batch_shape`` (``()`` for ``MergeTorchEnv``,
    ``(B,)`` for the batched envs): ``observation_spec``, ``action_spec``, ``reward_spec`` and
    ``done_spec``, each a ``Composite`` of that batch shape, its ``"agents"`` group of shape
    ``(*batch_shape, n_agents)`` (the keys in the module docstring); with ``regional`` a
    second reward, ``("agents", "regional_reward")``; ``n_features`` observation columns
    (``ldpd.envs.config.obs_features``)."""
    bs, A = tuple(batch_shape), int(n_agents)
    ag = (*bs, A)
    rewards = [REWARD[1]] + ([REGIONAL_REWARD[1]] if regional else [])

    def agents(**leaves) -> Composite:
        return Composite(leaves, shape=ag, device=device)

    return {
        "observation_spec": Composite({
            AGENTS: agents(**{
                OBSERVATION[1]: Unbounded(shape=(*ag, k_obs, int(n_features)),
                                          dtype=torch.float32, device=device),
                ACTION_MASK[1]: Binary(n=N_ACTIONS, shape=(*ag, N_ACTIONS), dtype=torch.bool,
                                       device=device),
                ALIVE[1]: Categorical(n=2, shape=ag, dtype=torch.bool, device=device)}),
            STATE: Unbounded(shape=(*bs, n_state, len(STATE_FEATURES)), dtype=torch.float32,
                             device=device),
            EPISODE: Composite({k: Unbounded(shape=(*bs, 1), dtype=torch.float32, device=device)
                                for k in EPISODE_KEYS}, shape=bs, device=device),
        }, shape=bs, device=device),
        "action_spec": Composite({AGENTS: agents(**{ACTION[1]: Categorical(
            n=N_ACTIONS, shape=ag, dtype=torch.int64, device=device)})}, shape=bs, device=device),
        "reward_spec": Composite({AGENTS: agents(**{k: Unbounded(
            shape=(*ag, 1), dtype=torch.float32, device=device) for k in rewards})},
            shape=bs, device=device),
        "done_spec": Composite(
            {k: Categorical(n=2, shape=(*bs, 1), dtype=torch.bool, device=device)
             for k in (DONE, TERMINATED, TRUNCATED)}, shape=bs, device=device),
    }


class MergeEnvBase(EnvBase):
    """What every ldpd TorchRL env shares: ``MergeTorchEnv`` (batch ``[]``), and the batched
    backend's ``BatchedMergeEnv`` and ``WorkerBatchedEnv`` (batch ``[B]``).

    Attributes: ``cfg`` (the validated env config), ``spec_road`` (the :class:`RoadSpec`),
    ``scenario``, ``density``, ``n_agents`` (A), ``n_state`` (S), ``k_obs`` (K), ``num_envs``
    (B; 1 for ``MergeTorchEnv``), and the specs of :func:`merge_specs`.

    The per-env interface (env ``b`` = batch index ``b``; ``MergeTorchEnv`` has only ``b = 0``),
    what the teacher and the recorder read, the same on every backend:

    * ``scenes(envs=None) -> list[Scene]``: the scenes of those envs in that order (None: all,
      in batch order); ``scene(b)``: one of them;
    * ``episode_end(b, episode_td=None) -> dict``: env b's end-of-episode metrics, the dict
      ``MergeEnv`` puts in ``info["episode"]`` (``ldpd.envs.metrics.episode_metrics``) for the
      episode that finished on the last step (called at another time: that episode so far);
      with ``episode_td`` (the done step's ``("episode", ...)`` tensordict, batch ``[B]`` or
      ``[]``) its values are taken from it, and ``pet``, ``n_hv`` and ``all_exited`` from the env;
    * ``counts(envs=None) -> (n_cav, n_hv)``: int64 arrays, those envs' current episodes' CAV
      and HV counts.
    """

    batch_locked = True

    def _configure(self, cfg: dict, spec_road: RoadSpec) -> None:
        """The config-derived attributes and the specs, for this env's batch size and device."""
        self.cfg, self.spec_road = cfg, spec_road
        self.scenario, self.density = cfg["scenario"], cfg["density"]
        self.n_agents = C.max_agents(cfg)
        self.n_state = C.max_vehicles(cfg)
        self.k_obs = int(cfg["obs_vehicles"])
        specs = merge_specs(self.batch_size, self.n_agents, self.k_obs, self.n_state, self.device,
                            regional=bool(cfg["regional_reward"]),
                            n_features=len(C.obs_features(cfg)))
        for name, spec in specs.items():
            setattr(self, name, spec)

    @property
    def num_envs(self) -> int:
        return int(self.batch_size.numel())

    def env_indices(self, envs: Sequence[int] | None = None) -> np.ndarray:
        """envs as an int64 array (None: every env, in batch order); IndexError when one is
        out of range."""
        B = self.num_envs
        if envs is None:
            return np.arange(B, dtype=np.int64)
        out = np.asarray([int(b) for b in envs], dtype=np.int64)
        if out.size and (out.min() < 0 or out.max() >= B):
            raise IndexError(f"env indices {out.tolist()} out of range 0..{B - 1}")
        return out

    # ------------------------------------------------------------------ per-env interface
    def scenes(self, envs: Sequence[int] | None = None) -> list[Scene]:
        raise NotImplementedError

    def scene(self, b: int = 0) -> Scene:
        return self.scenes([b])[0]

    def counts(self, envs: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def episode_end(self, b: int = 0, episode_td: TensorDictBase | None = None) -> dict:
        b = int(self.env_indices([b])[0])
        m = self._episode_end(b)
        if episode_td is not None:
            row = episode_td if episode_td.batch_dims == 0 else episode_td[b]
            m = episode_metrics(**{**m, **{k: row.get(k) for k in row.keys()}})
        return m

    def _episode_end(self, b: int) -> dict:
        """Env b's metrics dict from the env itself (``episode_end`` without a tensordict)."""
        raise NotImplementedError


class MergeTorchEnv(MergeEnvBase):
    """One ``MergeEnv`` (``self.env``) as a TorchRL env of batch ``[]``, with the per-env
    interface of :class:`MergeEnvBase` for its one env ``b = 0``: ``scenes()`` is
    ``[self.env.scene()]``, ``episode_end(0)`` the last step's ``info["episode"]`` (``last_info``),
    ``counts()`` the episode's ``([n_cav], [n_hv])``."""

    def __init__(self, config: dict | None = None, device: str | torch.device = "cpu",
                 render_mode: str | None = None):
        super().__init__(device=device, batch_size=torch.Size([]))
        from .merge import MergeEnv  # highway-env (and its matplotlib) only for this backend

        self.env = MergeEnv(config=config, render_mode=render_mode)
        self._configure(self.env.cfg, self.env.spec_road)
        self._rng = np.random.default_rng()
        self.last_info: dict = {}

    # ------------------------------------------------------------------
    def _set_seed(self, seed: int | None):
        self._rng = np.random.default_rng(seed)

    def _obs_td(self, obs: np.ndarray, info: dict, reward: np.ndarray | None = None) -> TensorDict:
        agents = {
            OBSERVATION[1]: torch.from_numpy(obs),
            ACTION_MASK[1]: torch.from_numpy(info["action_mask"]),
            ALIVE[1]: torch.from_numpy(info["alive"]),
        }
        if reward is not None:
            agents[REWARD[1]] = torch.from_numpy(reward).unsqueeze(-1)
            if "regional_rewards" in info:
                agents[REGIONAL_REWARD[1]] = torch.from_numpy(info["regional_rewards"]).unsqueeze(-1)
        return TensorDict(
            {AGENTS: TensorDict(agents, batch_size=[self.n_agents]),
             STATE: torch.from_numpy(info["state"]),
             EPISODE: self._episode_td(info)},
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
        if tensordict is not None and EPISODE_SEED in tensordict.keys():
            seed = int(tensordict.get(EPISODE_SEED).reshape(-1)[0])
        if seed is None:
            seed = int(self._rng.integers(0, 2**31 - 1))
        obs, info = self.env.reset(seed=seed)
        self.last_info = info
        td = self._obs_td(obs, info)
        for key in (DONE, TERMINATED, TRUNCATED):
            td.set(key, torch.zeros(1, dtype=torch.bool))
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(ACTION).detach().cpu().numpy().astype(np.int64)
        obs, _team, terminated, truncated, info = self.env.step(action)
        self.last_info = info
        td = self._obs_td(obs, info, reward=info["agent_rewards"])
        td.set(TERMINATED, torch.tensor([terminated]))
        td.set(TRUNCATED, torch.tensor([truncated]))
        td.set(DONE, torch.tensor([terminated or truncated]))
        return td

    # ------------------------------------------------------------------ per-env interface
    def scenes(self, envs: Sequence[int] | None = None) -> list[Scene]:
        return [self.env.scene() for _ in self.env_indices(envs)]

    def scene(self, b: int = 0) -> Scene:
        self.env_indices([b])
        return self.env.scene()

    def counts(self, envs: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        n = self.env_indices(envs).size
        return (np.full(n, self.env.n_cav, dtype=np.int64),
                np.full(n, self.env.n_hv, dtype=np.int64))

    def _episode_end(self, b: int) -> dict:
        ep = self.last_info.get("episode")
        return dict(ep) if ep is not None else self.env.episode_metrics()

    def render(self):
        return self.env.render()

"""Evaluation as the paper does it: whole episodes on fixed seeds, metrics aggregated.

``run_episodes`` drives an env of either backend with any ``act(td, env) -> td`` (a student
policy, or a driver such as the teacher driving every CAV): one episode per env of the batch
(the batched backend plays every seed of an evaluation point at once; a highway env one after
the other), records each episode to MCAP when given a recorder, and returns the env's
per-episode metrics (``env.episode_end(b)``). A driver with a ``reasoning(b)`` method has its
text recorded with each frame. ``summarise`` turns the metrics into the paper's numbers.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from ldpd.record.frames import make_frame
from ldpd.vocab import DONE, EPISODE_SEED, REWARD

Act = Callable[[TensorDict, object], TensorDict]


def student_act(actor, deterministic: bool = True, device: str | torch.device = "cpu") -> Act:
    """The student policy as a driver; it runs on ``device`` whatever device the env is on.
    ``deterministic``: argmax actions; otherwise sampled ones (:class:`SampledAct`)."""
    device = torch.device(device)
    if not deterministic:
        return SampledAct(actor, device)

    def act(td, env):
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            if td.device == device:
                return actor(td)
            return actor(td.to(device)).to(td.device)

    return act


class SampledAct:
    """Actions sampled from the student's policy with noise that depends only on each
    episode's seed and decision step (Gumbel-max over the masked logits: the policy's own
    categorical distribution). So a sampled evaluation of a seed is the same episode on
    either backend, alone or batched with other seeds or other runs' episodes, and two
    checkpoints are scored on the same draws (common random numbers)."""

    def __init__(self, actor, device: torch.device) -> None:
        from ldpd.students.networks import ACTOR_KEYS, masks_actions

        self.actor, self.device = actor, device
        self.masked = masks_actions(actor)
        self.keys = ACTOR_KEYS
        self.seeds: list[int] = []
        self.steps = np.zeros(0, dtype=np.int64)

    def start_batch(self, seeds) -> None:
        """A new batch of episodes, env b playing ``seeds[b]`` (``_play`` calls it)."""
        self.seeds = [int(s) for s in seeds]
        self.steps = np.zeros(len(self.seeds), dtype=np.int64)

    def __call__(self, td, env):
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.actor(td if td.device == self.device else td.to(self.device))
            logits = out.get(self.keys["logits"])
            if logits.shape[:-2].numel() != len(self.seeds):
                raise RuntimeError(f"sampled evaluation: {logits.shape[:-2].numel()} envs but "
                                   f"{len(self.seeds)} episode seeds (start_batch first)")
            lg = logits.reshape(len(self.seeds), *logits.shape[-2:])
            if self.masked:
                mask = out.get(self.keys["mask"]).reshape(lg.shape).bool()
                lg = lg.masked_fill(~mask, -math.inf)
            u = torch.stack([torch.rand(lg.shape[1:], dtype=torch.float64, generator=g)
                             for g in self._generators()]).clamp_min(1e-300)
            noisy = lg.double() - torch.log(-torch.log(u)).to(lg.device)
            action = noisy.argmax(-1).reshape(logits.shape[:-1])
            out.set(self.keys["action"], action.to(out.get(self.keys["action"]).dtype))
        self.steps += 1
        return out if td.device == self.device else out.to(td.device)

    def _generators(self):
        for seed, step in zip(self.seeds, self.steps.tolist()):
            state = np.random.SeedSequence([seed, step]).generate_state(2, np.uint64)
            yield torch.Generator().manual_seed(int(state[0] >> np.uint64(1)))


def run_episodes(env, act: Act, seeds, recorder=None, phase: str = "eval",
                 episode_offset: int = 0, meta: dict | None = None) -> list[dict]:
    """Play one episode per seed, ``env.num_envs`` at a time (one on a highway env, every seed
    of the point at once on a batched env of that size); returns each episode's metrics
    (``env.episode_end(b)`` on its first done step, the same dict on both backends) in seed
    order. With a recorder the episodes are written in seed order, as episode
    ``episode_offset + k``: a batch's frames are kept per env until all of its episodes end."""
    B = int(env.num_envs)
    seeds = [int(s) for s in seeds]
    out: list[dict] = []
    for start in range(0, len(seeds), B):
        chunk = seeds[start:start + B]
        if len(chunk) != B:
            raise ValueError(f"{len(seeds)} seeds do not fill batches of the env's {B} envs: "
                             "build the evaluation env with as many envs as seeds")
        out += _play(env, act, chunk, [recorder] * B, phase,
                     [episode_offset + start + b for b in range(B)], [meta] * B)
    return out


def run_episode_groups(env, act: Act, groups: list[dict], phase: str = "eval") -> list[list[dict]]:
    """Several runs' evaluation episodes as one batch (a population's runs whose evaluation
    point falls on the same batch): group g is ``{"seeds", "recorder", "offset", "meta"}``,
    its episodes recorded in its recorder from episode ``offset`` on, exactly as
    ``run_episodes`` would record them alone; ``act`` acts for the whole batch (group g's
    slice by group g's policy). ``env`` has one env per seed of all groups."""
    seeds, recs, offsets, metas, sizes = [], [], [], [], []
    for g in groups:
        n = len(g["seeds"])
        seeds += [int(x) for x in g["seeds"]]
        recs += [g.get("recorder")] * n
        offsets += [int(g.get("offset", 0)) + i for i in range(n)]
        metas += [g.get("meta")] * n
        sizes.append(n)
    if int(env.num_envs) != len(seeds):
        raise ValueError(f"the env has {env.num_envs} envs for {len(seeds)} seeds")
    out = _play(env, act, seeds, recs, phase, offsets, metas)
    split, start = [], 0
    for n in sizes:
        split.append(out[start:start + n])
        start += n
    return split


def _play(env, act: Act, seeds: list[int], recorders: list, phase: str, offsets: list[int],
          metas: list) -> list[dict]:
    """One batch of episodes, one per env, from ``seeds``; env b's recorder, episode number
    and meta are ``recorders[b]``, ``offsets[b]`` and ``metas[b]``."""
    reasoning = getattr(act, "reasoning", None)
    end_episode = getattr(act, "end_episode", None)
    if getattr(act, "start_batch", None) is not None:  # a sampled policy's per-episode noise
        act.start_batch(seeds)
    shape = tuple(env.batch_size)  # () for one highway env, (B,) for a batched env
    B = len(seeds)
    td = env.reset(TensorDict({EPISODE_SEED: torch.tensor(seeds).reshape(*shape, 1)
                               if shape else torch.tensor(seeds)}, shape))
    recording = any(r is not None for r in recorders)
    counts = env.counts(list(range(B))) if recording else None
    frames: list[list[dict]] = [[] for _ in range(B)]
    out: list[dict | None] = [None] * B
    while any(o is None for o in out):
        td = act(td, env)
        td = env.step(td)
        done = td.get(("next", DONE)).reshape(-1)
        if recording:
            live = [b for b in range(B) if out[b] is None and recorders[b] is not None]
            scenes = env.scenes(live)
            reward = td.get(("next", *REWARD))
            for b, scene in zip(live, scenes):
                tb, rb = (td[b], reward[b]) if shape else (td, reward)
                frames[b].append(make_frame(scene, tb, rb,
                                            reasoning(b) if reasoning is not None else None))
        for b in done.nonzero().reshape(-1).tolist():
            if out[b] is None:  # later steps of a finished env of the batch are ignored
                out[b] = {**env.episode_end(b), "seed": seeds[b]}
                if end_episode is not None:  # a driver that learns from its episodes (DiLu)
                    end_episode(b, out[b], env)
        if not shape and out[0] is not None:
            break
        td = step_mdp(td)
    for b in range(B) if recording else ():
        rec = recorders[b]
        if rec is None:
            continue
        info = {"seed": seeds[b], "phase": phase, "scenario": env.scenario,
                "density": env.density, "n_cav": int(counts[0][b]),
                "n_hv": int(counts[1][b]), **(metas[b] or {})}
        if rec.start_episode(offsets[b], info):
            for frame in frames[b]:
                rec.log_step(frame)
            rec.end_episode(out[b])
    return out


def _nanmean(xs) -> float:
    xs = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return float(np.mean(xs)) if xs else float("nan")


def summarise(episodes: list[dict]) -> dict:
    rewards = [e["reward"] for e in episodes]
    pets = [p for e in episodes for p in e["pet"]]
    return {
        "episodes": len(episodes),
        "reward": float(np.mean(rewards)),
        "reward_std": float(np.std(rewards)),
        "collision_rate": float(np.mean([bool(e["collision"]) for e in episodes])),
        "success_rate": float(np.mean([bool(e["success"]) for e in episodes])),
        "avg_speed": _nanmean([e["avg_speed"] for e in episodes]),
        "avg_pet": float(np.mean(pets)) if pets else float("nan"),
    }

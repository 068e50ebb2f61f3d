"""The one training loop every algorithm shares (collect -> advantage once -> epochs).

    for batch in Collector(env, policy):          # num_envs x steps_per_batch frames
        kl_weight = lambda(episode)                 # the teacher's share, 0 after teaching
        for part in batch.split(one env each):      # train.update_schedule=episode (batch: whole)
            logs = algorithm.update(part, kl_weight)  # TorchRL loss + lambda * KL(teacher||student)
        every eval_every episodes: evaluate, metrics.csv row, checkpoints last/best

A run directory holds ``.hydra/``, ``metrics.csv``, ``eval.json``, ``checkpoints/`` and
``mcap/``. ``resume=PATH`` continues a run from its last checkpoint.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict.nn import InteractionType, TensorDictModuleBase
from tensordict.nn.probabilistic import interaction_type
from torchrl.collectors import Collector
from torchrl.modules import MaskedCategorical, ProbabilisticActor

from ldpd.config import ExperimentConfigError, env_overrides
from ldpd.legacy import run_values
from ldpd.envs.config import traffic_counts
from ldpd.environment import (base_env, make_env, make_policy, record_transform,
                              teacher_transform)
from ldpd.evaluation import run_episode_groups, run_episodes, student_act, summarise
from ldpd.loggers import CSVLogger, Loggers, WandbLogger
from ldpd.record import RunRecorder
from ldpd.students.algorithms import make_algorithm
from ldpd.students.distill import kl_weight
from ldpd.students.networks import (StackedActors, actor_network, make_actor, make_critic,
                                    masks_actions, policy_mask)
from ldpd.teacher.teacher import make_safety_checker
from ldpd.teacher.transform import TeacherExecutor, make_teacher
from ldpd.vocab import (ACTION, ACTION_LOG_PROB, ACTION_MASK, ALIVE, DONE, EPISODE, LOGITS,
                        OBSERVATION, STATE, TEACHER_ACTION, TEACHER_VALID)

log = logging.getLogger("ldpd")


def quiet_libraries() -> None:
    """litellm logs every completion at INFO; a teaching phase makes thousands."""
    for name in ("LiteLLM", "LiteLLM Router", "LiteLLM Proxy", "httpx"):
        logging.getLogger(name).setLevel(logging.WARNING)


def seed_everything(seed: int, threads: int = 1) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    torch.set_num_threads(int(threads))


def resolve_device(name: str) -> torch.device:
    """``device=cpu|cuda|cuda:N``: where the students (and the batched backend) run."""
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise ExperimentConfigError(f"device={name!r}: allowed values are cpu, cuda, cuda:N") from None
    if device.type not in ("cpu", "cuda"):
        raise ExperimentConfigError(f"device={name!r}: allowed values are cpu, cuda, cuda:N")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ExperimentConfigError(f"device={name!r}: torch sees no GPU here "
                                        "(torch.cuda.is_available() is False); use device=cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ExperimentConfigError(
                f"device={name!r}: only {torch.cuda.device_count()} GPU(s) here")
    return device


def build_env(cfg, num_envs: int, seed: int, teacher=None, record: dict | None = None,
              backend: str | None = None, device: torch.device | str = "cpu",
              group_seeds: list[int] | None = None, regional: bool = False):
    """The run's env from its config (``ldpd.environment.make_env`` does the building); with
    ``regional`` it also gives each CAV its regional reward (for ``algo.reward_type=regional``)."""
    backend = backend or cfg.env.backend
    # The teacher and the shield read every env's full scene: keep highway envs in this process.
    parallel = bool(cfg.env.parallel) and teacher is None and not cfg.safety.students
    workers = int(cfg.env.workers) if backend == "batched" else 1
    if workers > num_envs:  # e.g. env.workers=2 with env.num_envs=1: one env per worker at most
        log.warning("env.workers=%d > %d envs: using %d worker(s)", workers, num_envs, num_envs)
        workers = num_envs
    return make_env(num_envs=num_envs, seed=seed, parallel=parallel, backend=backend,
                    record=record, workers=workers, teacher=teacher,
                    labels=str(cfg.teaching.labels) if teacher is not None else "sync",
                    group_seeds=group_seeds,
                    device=str(device) if backend == "batched" else "cpu",
                    **{**env_overrides(cfg), **({"regional_reward": True} if regional else {})})


def build_students(cfg, env, device: torch.device | str = "cpu"):
    obs_shape = tuple(env.observation_spec[OBSERVATION].shape[-2:])
    n_actions = int(env.observation_spec[ACTION_MASK].shape[-1])
    state_shape = tuple(env.observation_spec[STATE].shape[-2:])
    hidden = [int(h) for h in cfg.algo.hidden]
    actor = make_actor(obs_shape, n_actions, hidden, bool(cfg.algo.action_masking)).to(device)
    critic = make_critic(state_shape, obs_shape, hidden).to(device)
    return make_algorithm(cfg.algo, actor, critic)


def resolve_checkpoint(path: str | Path) -> Path:
    p = Path(path).expanduser()
    if p.is_dir():
        p = p / "checkpoints" / "last.pt"
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} not found (give a .pt file or a run "
                                "directory with checkpoints/last.pt)")
    return p


def load_checkpoint(path: str | Path) -> dict:
    p = resolve_checkpoint(path)
    try:
        state = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same error to a user
        raise ValueError(f"checkpoint {str(p)!r} cannot be read: {type(e).__name__}: {e}") from None
    for key in ("algo", "config", "episode"):
        if not isinstance(state, dict) or key not in state:
            raise ValueError(f"checkpoint {str(p)!r} is not an ldpd checkpoint (no {key!r})")
    cfg = state["config"]
    for key in ("scenario", "density", "seed", "algo", "env"):
        if not isinstance(cfg, dict) or key not in cfg:
            raise ValueError(f"checkpoint {str(p)!r} has no {key!r} in its config: written by "
                             "another ldpd version, or not by ldpd.run")
    return state


class Progress:
    """A tqdm bar on a terminal; plain log lines otherwise."""

    def __init__(self, total: int, mode: str, initial: int = 0, prefix: str = ""):
        self.prefix = prefix  # a population's lines name their run
        self.mode = ("bar" if sys.stderr.isatty() else "log") if mode == "auto" else mode
        self.bar = None
        if self.mode == "bar":
            from tqdm import tqdm  # only on a terminal

            self.bar = tqdm(total=total, initial=initial, unit="ep", dynamic_ncols=True)

    def update(self, episode: int, postfix: dict) -> None:
        if self.bar is not None:
            self.bar.n = episode
            self.bar.set_postfix(postfix, refresh=True)

    def line(self, text: str) -> None:
        if self.mode == "log":
            log.info(self.prefix + text)
        elif self.bar is not None:
            self.bar.write(self.prefix + text)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def record_settings(cfg, run_dir: Path) -> dict | None:
    """The training recorder's settings of a run (None: training episodes not recorded)."""
    if not (cfg.record.enabled and int(cfg.record.train_every) > 0):
        return None
    return {"run_dir": str(run_dir), "train_every": int(cfg.record.train_every),
            "config": OmegaConf.to_container(cfg, resolve=True, enum_to_str=True),
            "episodes_per_file": int(cfg.record.episodes_per_file)}


def run_teacher(cfg):
    """The run's teacher (None without one), with the model it talks to in the log."""
    if cfg.teacher.kind == "none":
        return None
    log.info("teacher: model %s%s", cfg.teacher.model,
             f" at {cfg.teacher.api_base}" if cfg.teacher.api_base else "")
    return make_teacher(cfg.teacher, cfg.safety, int(cfg.seed))


# What a resumed run may change (prefixes of dotted keys): its budget, and how it is executed
# and logged. Nothing here draws from the run's random streams or enters its updates.
RESUME_MAY_CHANGE = ("train.episodes", "train.max_minutes", "train.progress", "resume",
                     "checkpoint", "driver", "dilu", "experiment", "logger", "record", "threads",
                     "device", "env.workers", "env.parallel", "teacher.timeout_s",
                     "teacher.round_timeout_s", "teacher.num_retries", "teacher.retry_backoff_s",
                     "teacher.breaker_failures", "teacher.breaker_cooldown_s",
                     "teacher.setup_failures", "teacher.concurrency", "teacher.cache_dir",
                     "teacher.cache_mode", "teacher.api_base", "teacher.api_key_env",
                     "teacher.max_requests", "teacher.tools_warn_after",
                     "teacher.straggler_factor", "teacher.straggler_min_s")


def resume_may_change(key: str) -> bool:
    return any(key == p or key.startswith(p + ".") for p in RESUME_MAY_CHANGE)


def override_value(v) -> str:
    """A config value as a Hydra command-line override writes it."""
    if isinstance(v, bool):
        return str(v).lower()
    if v is None:
        return "null"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(override_value(x) for x in v) + "]"
    return str(v)


class Trainer:
    """One run: its config, run directory, students, schedule, RNG streams, evaluations,
    loggers, recorder and checkpoints. Alone (``Trainer(cfg, run_dir).train()``) it builds its
    env; in a population (``ldpd.population``) it is handed ``shared``: its group of the
    population's env (``ldpd.environment.EnvGroup``), its teacher, and its RNG streams as
    they stood after its teacher was made, so everything it draws is what it would draw
    alone."""

    def __init__(self, cfg, run_dir: Path, shared: dict | None = None):
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        (self.run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
        self.device = resolve_device(str(cfg.device))
        self.teacher_cfg = cfg.teacher if cfg.teacher.kind != "none" else None
        if shared is None:
            seed_everything(int(cfg.seed), int(cfg.threads))
            quiet_libraries()
            teacher = run_teacher(cfg)
            self.env = build_env(cfg, int(cfg.env.num_envs), int(cfg.seed), teacher,
                                 regional=cfg.algo.reward_type == "regional",
                                 record=record_settings(cfg, self.run_dir), device=self.device)
            self.group = None
            self.rng = None  # alone, the run owns the process's generators
        else:
            self.env, self.group = shared["env"], shared["group"]
            self.rng = shared["rng"]
            self.rng.load()
        self.algo = build_students(cfg, self.env, self.device)
        # Evaluation is the paper's protocol (whole episodes on fixed seeds) on eval.backend
        # (default: the run's backend); the batched backend plays a point's episodes at once.
        self.eval_backend = str(cfg.eval.backend or cfg.env.backend)
        self._eval_envs: dict[int, object] = {}
        self.eval_env = self._eval_env(1)
        self.episode = 0
        self.frames = 0
        self.wall_offset = 0.0
        self.resumed_at = 0  # the episode this process began at (0, or a checkpoint's)
        self.best_reward = -math.inf
        self.recent: list[dict] = []
        self.recorded = 0  # evaluation episodes written to MCAP so far (their file numbers)
        if cfg.resume:
            self._resume(cfg.resume)
        sinks = [CSVLogger(self.run_dir / "metrics.csv")]
        if cfg.logger.kind == "wandb":
            sinks.append(WandbLogger(self.run_dir, cfg.logger.project,
                                     OmegaConf.to_container(cfg, resolve=True, enum_to_str=True),
                                     name=self.run_dir.name, mode=cfg.logger.wandb_mode))
        self.loggers = Loggers(sinks)
        self.recorder = self._make_recorder()
        if self.rng is not None:
            self.rng.save()

    # ------------------------------------------------------------------ pieces
    def _config_dict(self) -> dict:
        return OmegaConf.to_container(self.cfg, resolve=True, enum_to_str=True)

    def _make_recorder(self):
        if not self.cfg.record.enabled:
            return None
        rec = RunRecorder(self.run_dir, episodes_per_file=int(self.cfg.record.episodes_per_file))
        rec.start_run(self._config_dict(), self.eval_env.spec_road.to_dict())
        return rec

    def _resume(self, path: str) -> None:
        state = load_checkpoint(path)
        if state["config"]["algo"]["name"] != self.cfg.algo.name:
            raise ValueError(f"resume={path!r} is a {state['config']['algo']['name']} run, "
                             f"not {self.cfg.algo.name}")
        self._check_same_run(path, state["config"])
        self.algo.load_state_dict(state["algo"])
        self.episode, self.frames = int(state["episode"]), int(state["frames"])
        self.resumed_at = self.episode
        self.wall_offset = float(state.get("wall_s", 0.0))
        self.best_reward = float(state.get("best_reward", -math.inf))
        self.recorded = int(state.get("recorded", 0))
        torch.set_rng_state(state["torch_rng"])
        np.random.set_state(state["numpy_rng"])
        # The env draws new episodes from a stream keyed on where the run stopped.
        self._env_view().set_seed(int(self.cfg.seed) + 7919 * self.episode)
        src = resolve_checkpoint(path).parent.parent / "metrics.csv"
        dst = self.run_dir / "metrics.csv"
        if src.exists():  # the rows up to the checkpoint (a kill may have left one more)
            lines = src.read_text().splitlines()
            keep = [lines[0]] + [l for l in lines[1:] if int(float(l.split(",")[0])) <= self.episode]
            dst.write_text("\n".join(keep) + "\n")
        log.info("resumed from %s at episode %d", path, self.episode)

    def _check_same_run(self, path: str, before: dict) -> None:
        """Every setting that shapes the run must be the one it began with (its curve would
        mix two experiments): a forgotten override on resume, or a default changed since the
        checkpoint was written (eval.deterministic in the sixth session, env.speed_limit in the
        fourth, env.remove_exited in the seventh), would otherwise do that silently. Only the
        budget and how the run is executed and logged (``RESUME_MAY_CHANGE``) may differ; a key
        the checkpoint's config lacks (added since) is compared where ``ldpd.legacy`` knows
        what it ran with."""
        was = run_values(before)
        is_ = run_values(OmegaConf.to_container(self.cfg, resolve=True, enum_to_str=True))
        bad = [k for k in was if k in is_ and was[k] != is_[k] and not resume_may_change(k)]
        if bad:
            fix = " ".join(f"{k}={override_value(was[k])}" for k in bad)
            raise ValueError(f"resume={path!r} ran with "
                             + ", ".join(f"{k}={was[k]}" for k in bad) + ", this run says "
                             + ", ".join(f"{k}={is_[k]}" for k in bad)
                             + f": add {fix} to go on as it began")

    def save(self, name: str) -> None:
        state = {
            "algo": self.algo.state_dict(),
            "config": self._config_dict(),
            "episode": self.episode,
            "frames": self.frames,
            "wall_s": self.wall_s(),
            "best_reward": self.best_reward,
            "recorded": self.recorded,
            "torch_rng": torch.get_rng_state(),
            "numpy_rng": np.random.get_state(),
        }
        tmp = self.run_dir / "checkpoints" / f".{name}.pt.tmp"
        torch.save(state, tmp)
        tmp.replace(self.run_dir / "checkpoints" / f"{name}.pt")  # atomic: never a torn file

    def wall_s(self) -> float:
        return self.wall_offset + time.perf_counter() - self._t0

    def kl_weight(self) -> float:
        if self.teacher_cfg is None:
            return 0.0
        t = self.cfg.teaching
        return kl_weight(self.episode, t.lambda0, int(t.episodes), float(t.lambda_floor),
                         int(t.lambda_floor_until))

    def teaching_phase(self) -> bool:
        """The first ``teaching.episodes`` (the extra steps'); a ``lambda_floor`` keeps the
        KL term, not the phase, after them."""
        return self.teacher_cfg is not None and self.episode < int(self.cfg.teaching.episodes)

    def _eval_env(self, n: int):
        """The evaluation env for ``n`` seeds at once (highway: one env, seeds in turn)."""
        n = n if self.eval_backend == "batched" else 1
        if n not in self._eval_envs:
            self._eval_envs[n] = build_env(self.cfg, n, int(self.cfg.seed) + 1,
                                           backend=self.eval_backend, device=self.device)
        return self._eval_envs[n]

    def evaluate(self, seeds, phase: str) -> tuple[dict, list[dict]]:
        eps = run_episodes(self._eval_env(len(seeds)), student_act(self.algo.actor,
                                                      bool(self.cfg.eval.deterministic),
                                                      self.device),
                           seeds, recorder=self.recorder, phase=phase,
                           episode_offset=self.recorded, meta={"train_episode": self.episode})
        self.recorded += len(seeds)
        return summarise(eps), eps

    # ------------------------------------------------------------------ the loop
    def streams(self):
        """This run's random streams while it acts or learns (a no-op alone)."""
        return contextlib.nullcontext() if self.rng is None else self.rng.active()

    def _env_view(self):
        """The per-env interface of this run's envs (the whole env when alone)."""
        return base_env(self.env) if self.group is None else self.group

    def _policy(self):
        shield = None
        if self.cfg.safety.students:  # the students' own actions through the Safety Checker
            shield = make_safety_checker(self.cfg.safety, int(self.cfg.seed))
        return make_policy(self.algo.actor, self.env, execute=str(self.cfg.teaching.execute),
                           shield=shield, group=self.group)

    def _set_teaching(self) -> None:
        t = teacher_transform(self.env)
        if t is not None:
            on = self.kl_weight() > 0  # off after teaching unless a lambda_floor keeps it
            if self.group is None:
                t.active = on
            else:
                t.set_active(self.group.index, on)

    def train(self) -> dict:
        return train_together([self])[0]

    @property
    def finished(self) -> bool:
        return self.episode >= int(self.cfg.train.episodes)

    def begin(self, progress: Progress) -> None:
        self.progress = progress
        self._t0 = time.perf_counter()
        self.next_eval = (self.episode // self.cfg.train.eval_every + 1) * self.cfg.train.eval_every
        self.last_logs: dict = {}
        self.sps_t, self.sps_frames = time.perf_counter(), self.frames
        self.pending_eval: tuple | None = None  # a population evaluates its due runs together
        if self.episode == 0:
            self._due(self.last_logs, 0.0)

    def _due(self, logs: dict, sps: float) -> None:
        if self.group is not None:
            self.pending_eval = (logs, sps)
        else:
            self._eval_point(logs, sps, self.progress)

    def learn(self, batch) -> None:
        """This run's part of one collected batch: count its episodes, update the students
        (with the teacher's share of the loss while teaching), evaluate when a point is due."""
        cfg, progress = self.cfg, self.progress
        total = int(cfg.train.episodes)
        w = self.kl_weight()  # the schedule at the start of this batch
        taught = w > 0 and self.teaching_phase()
        done = batch.get(("next", DONE)).squeeze(-1)
        finished = batch.get(("next", EPISODE))[done]
        self.episode += int(done.sum())
        self.frames += batch.numel()
        self.recent += [{"reward": float(r), "success": float(s)} for r, s in
                        zip(finished.get("reward").reshape(-1),
                            finished.get("success").reshape(-1))]
        self.recent = self.recent[-50:]
        steps = {}
        if taught:  # teaching: more gradient steps per batch (see TeachingConfig)
            steps = {"epochs": max(int(cfg.algo.epochs), int(cfg.teaching.update_epochs)),
                     "minibatches": max(int(cfg.algo.minibatches),
                                        int(cfg.teaching.update_minibatches))}
            if cfg.teaching.extra_steps == "kl":  # beyond the algorithm's own steps: KL only
                steps["kl_only_after"] = int(cfg.algo.epochs) * int(cfg.algo.minibatches)
        if w > 0:
            advice = teacher_transform(self.env)
            if advice is not None:  # asynchronous labels: what has arrived by now
                advice.fill(batch, float(cfg.teaching.label_wait_s))
        parts = [batch]
        if cfg.train.update_schedule == "episode" and batch.ndim == 2 and batch.shape[0] > 1:
            parts = [batch[b:b + 1] for b in range(batch.shape[0])]  # one update per env
        per_part = [self.algo.update(part, kl_weight=w, **steps) for part in parts]
        logs = {k: float(np.nanmean([p[k] for p in per_part if k in p]))
                for k in per_part[-1]} if len(per_part) > 1 else per_part[0]
        if taught:
            self._teaching_line(progress)
        self._set_teaching()
        logs["kl_weight"] = w
        self.last_logs = logs
        now = time.perf_counter()
        sps = (self.frames - self.sps_frames) / max(now - self.sps_t, 1e-9)
        progress.update(min(self.episode, total), {"SPS": f"{sps:.0f}"})
        if self.episode >= self.next_eval or self.episode >= total:
            self._due(logs, sps)
            self.next_eval = (self.episode // cfg.train.eval_every + 1) * cfg.train.eval_every
            self.sps_t, self.sps_frames = time.perf_counter(), self.frames

    def end(self) -> dict:
        """The final evaluation, or, when stopped early (``train.max_minutes``), a checkpoint
        to resume from."""
        self.progress.close()
        if not self.finished:
            self.save("last")
            self.close()
            return {"stopped_at": self.episode}
        result = self.final_eval()
        self.close()
        return result

    def eval_seeds(self) -> list[int]:
        """The episodes of an evaluation point during training (not the final 30 seeds): the
        same ones at every point, or (``eval.interval_seeds=rotating``) the point's own, by
        its place in the schedule (resumes give the same)."""
        base, n = int(self.cfg.eval.interval_seed_offset), int(self.cfg.train.eval_episodes)
        if self.cfg.eval.interval_seeds == "rotating":
            base += n * (self.episode // int(self.cfg.train.eval_every))
        return [base + i for i in range(n)]

    def _eval_point(self, logs: dict, sps: float, progress: Progress,
                    summary: dict | None = None) -> None:
        """An evaluation point: evaluate (unless a population did, ``summary``), log the
        metrics.csv row, checkpoint."""
        if summary is None:
            summary, _ = self.evaluate(self.eval_seeds(), phase="eval")
        row = {
            "episode": self.episode, "frames": self.frames,
            "eval_reward": summary["reward"], "eval_reward_std": summary["reward_std"],
            "collision_rate": summary["collision_rate"], "success_rate": summary["success_rate"],
            "avg_speed": summary["avg_speed"], "avg_pet": summary["avg_pet"],
            "wall_s": self.wall_s(), "sps": sps,
            "train_reward": float(np.mean([r["reward"] for r in self.recent])) if self.recent else None,
            "train_success": float(np.mean([r["success"] for r in self.recent])) if self.recent else None,
            **logs,
        }
        if self.teacher_cfg is not None:
            row.update(self._teacher_stats())
        self.loggers.log(row)
        progress.line(f"episode {self.episode}: eval reward {summary['reward']:.2f}, success "
                      f"{summary['success_rate']:.2f}, collisions {summary['collision_rate']:.2f}"
                      f", speed {summary['avg_speed']:.2f} m/s, SPS {sps:.0f}")
        progress.update(self.episode, {"eval": f"{summary['reward']:.1f}", "SPS": f"{sps:.0f}"})
        self.save("last")
        if summary["reward"] > self.best_reward:
            self.best_reward = summary["reward"]
            self.save("best")

    def _teacher_stats(self) -> dict:
        t = teacher_transform(self.env)
        if t is None:
            return {}
        return t.stats() if self.group is None else t.stats(self.group.index)

    def _teaching_line(self, progress: Progress) -> None:
        """One line per batch while teaching: the teacher's requests, latency, fallbacks and
        the time the teaching phase still needs at this rate."""
        st = self._teacher_stats()
        taught = max(min(self.episode, int(self.cfg.teaching.episodes)), 1)
        # the teacher's counters start with this process (a resumed run's at its checkpoint)
        since = max(min(self.episode, int(self.cfg.teaching.episodes)) - self.resumed_at, 1)
        per_ep = st.get("teacher/decide_s", 0.0) / since
        left = max(int(self.cfg.teaching.episodes) - self.episode, 0)
        wall = self.wall_s()
        eta = wall / taught * left
        requests = ""
        if "teacher/requests" in st:  # an LLM (the vectorised expert makes no requests)
            requests = (f"{st['teacher/requests']:.0f} requests "
                        f"({st['teacher/requests'] / taught:.1f}/episode, mean latency "
                        f"{st.get('teacher/latency_mean_s', 0.0):.3f} s), ")
        if "teacher/labels_async" in st:  # teaching.labels=async: labels that came too late
            requests += f"labels late {st['teacher/labels_late_rate']:.1%}, "
        progress.line(
            f"teaching {min(self.episode, int(self.cfg.teaching.episodes))}/"
            f"{int(self.cfg.teaching.episodes)} episodes: {requests}fallbacks "
            f"{st.get('teacher/fallback_rate', 0.0):.1%}, teacher {per_ep:.2f} s/episode, "
            f"ETA of the teaching phase {eta / 60:.1f} min")

    def final_eval(self) -> dict:
        cfg = self.cfg
        summary, episodes = self.evaluate(list(cfg.eval.seeds), phase="final")
        result = {"algo": cfg.algo.name, "scenario": int(cfg.scenario),
                  "density": str(cfg.density), "seed": int(cfg.seed),
                  "deterministic": bool(cfg.eval.deterministic),
                  "remove_exited": bool(env_overrides(cfg)["remove_exited"]),
                  **traffic_counts(env_overrides(cfg)), **summary}
        if self.teacher_cfg is not None:  # how much of the teaching was the teacher's own answer
            st = self._teacher_stats()
            result["teacher_model"] = str(self.teacher_cfg.model)
            result["teacher_fallback_rate"] = float(st.get("teacher/fallback_rate", 0.0))
            warn_fallbacks(result["teacher_fallback_rate"], str(self.teacher_cfg.model))
        write_json(self.run_dir / "eval.json", result)
        write_json(self.run_dir / "eval_episodes.json", episodes)
        return result

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.close()
        self.loggers.close()
        own = [] if self.group is not None else [self.env]  # a population closes its env
        advice = teacher_transform(self.env) if own else None
        if advice is not None:
            advice.close()
        for env in (*own, *self._eval_envs.values()):
            try:
                env.close()
            except Exception:  # noqa: BLE001 - closing is best effort at shutdown
                pass


class RNGStreams:
    """A run's own random streams (torch's, CUDA's where used, numpy's global and Python's):
    in a population each run draws from its own, so it draws what it would alone."""

    def __init__(self):
        self.save()

    def save(self) -> None:
        self.state = (torch.get_rng_state(), np.random.get_state(), random.getstate(),
                      torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None)

    def load(self) -> None:
        t, n, p, c = self.state
        torch.set_rng_state(t)
        np.random.set_state(n)
        random.setstate(p)
        if c is not None:
            torch.cuda.set_rng_state_all(c)

    @contextlib.contextmanager
    def active(self):
        self.load()
        try:
            yield
        finally:
            self.save()

    def multinomial(self, probs: torch.Tensor) -> torch.Tensor:
        """``torch.multinomial(probs, 1, True)`` drawn from these torch streams only (~4 us
        to swap against ~130 us for all four; no context manager: a population draws K
        times a step)."""
        t, n, p, c = self.state
        torch.set_rng_state(t)
        if c is not None:
            torch.cuda.set_rng_state_all(c)
        out = torch.multinomial(probs, 1, True)
        self.state = (torch.get_rng_state(), n, p,
                      torch.cuda.get_rng_state_all() if c is not None else None)
        return out


class PopulationPolicy(TensorDictModuleBase):
    """The collector's policy for a population: run k's policy acts on its ``size`` envs of
    the batch, in its own random streams."""

    def __init__(self, trainers: list["Trainer"], size: int):
        super().__init__()
        self.trainers = trainers
        self.policies = torch.nn.ModuleList([t._policy() for t in trainers])
        self.size = int(size)
        self.in_keys = list(self.policies[0].in_keys)
        self.out_keys = list(self.policies[0].out_keys)
        # Plain actors of one architecture, or teacher executors that act as their actor this
        # step (no shield, the teacher not acting: LDPD with teaching.execute=student, or after
        # its teaching phase): one stacked forward and one distribution for all runs, and only
        # the draws per run, in its own stream. CPU only: there baddbmm's slices are
        # nn.Linear's products bit for bit; on a GPU the batched kernel may sum in another
        # order, and a population promises exact runs.
        actors = [p if type(p) is ProbabilisticActor else
                  p.actor if (isinstance(p, TeacherExecutor) and p.checker is None
                              and type(p.actor) is ProbabilisticActor) else None
                  for p in self.policies]
        self.masked = [masks_actions(a if a is not None else p)  # algo.action_masking per run
                       for a, p in zip(actors, self.policies)]
        self.executors = [p for p in self.policies if isinstance(p, TeacherExecutor)]
        nets = [actor_network(a) if a is not None else None for a in actors]
        on_cpu = all(t.device.type == "cpu" for t in trainers)
        self.stacked = StackedActors(nets) if on_cpu and StackedActors.compatible(nets) else None

    def forward(self, td):
        sampling = interaction_type() == InteractionType.RANDOM
        if (sampling and self.stacked is not None
                and all(e.acts_as_actor() for e in self.executors)):
            return self._stacked_forward(td)
        n = self.size
        # only what a policy reads is sliced (the step's tensordict holds much more)
        sub = td.select(*self.in_keys, ALIVE, TEACHER_ACTION, TEACHER_VALID, strict=False)
        obs, mask = td.get(OBSERVATION), td.get(ACTION_MASK)
        parts: dict = {key: [] for key in self.out_keys}
        for k, (t, policy) in enumerate(zip(self.trainers, self.policies)):
            sl = slice(k * n, (k + 1) * n)
            with t.streams():
                if sampling and isinstance(policy, ProbabilisticActor):
                    # the actor's own computation without its tensordict plumbing (~1 ms a
                    # call): the same logits, the same draw from the same stream, bit for bit
                    logits = actor_network(policy)(obs[sl])
                    dist = MaskedCategorical(logits=logits,
                                             mask=policy_mask(mask[sl], self.masked[k]))
                    action = dist.sample()
                    out = {LOGITS: logits, ACTION: action, ACTION_LOG_PROB: dist.log_prob(action)}
                else:
                    res = policy(sub[sl])
                    out = {key: res.get(key) for key in self.out_keys}
            for key in self.out_keys:
                parts[key].append(out[key])
        for key, values in parts.items():
            td.set(key, torch.cat(values, 0))
        return td

    def _stacked_forward(self, td):
        """What the loop above computes, with the per-run work cut to the draw: the logits
        and the masked distribution are row-wise the same for all runs at once, and
        ``Categorical.sample`` is one ``multinomial`` over the rows of the probabilities,
        made here on each run's rows in that run's torch stream."""
        logits = self.stacked.logits(td.get(OBSERVATION))
        mask = td.get(ACTION_MASK)
        if not all(self.masked):
            n = self.size
            mask = torch.cat([policy_mask(mask[k * n:(k + 1) * n], m)
                              for k, m in enumerate(self.masked)], 0)
        dist = MaskedCategorical(logits=logits, mask=mask)
        probs = dist.probs
        rows = probs.reshape(len(self.trainers), -1, probs.shape[-1])
        draws = []
        for k, t in enumerate(self.trainers):
            draws.append((t.rng.multinomial(rows[k]) if t.rng is not None
                          else torch.multinomial(rows[k], 1, True)).T)
        action = torch.cat(draws, 1).reshape(probs.shape[:-1])
        td.set(LOGITS, logits)
        td.set(ACTION, action)
        td.set(ACTION_LOG_PROB, dist.log_prob(action))
        return td


def evaluate_due(trainers: list[Trainer]) -> None:
    """A population's runs whose evaluation point is due in this batch, evaluated as one batch
    of their episodes (``run_episode_groups``): each run's slice by its own policy, in its
    own streams, recorded in its own files; then each run logs and checkpoints as alone."""
    due = [t for t in trainers if getattr(t, "pending_eval", None) is not None]
    if not due:
        return
    lead = trainers[0]  # owns the evaluation envs (one per size; the runs share the config)
    if lead.eval_backend != "batched":  # highway-env evaluates one episode at a time anyway
        for t in due:
            logs, sps = t.pending_eval
            t.pending_eval = None
            with t.streams():
                t._eval_point(logs, sps, t.progress)
        return
    acts = [(t, student_act(t.algo.actor, bool(t.cfg.eval.deterministic), t.device))
            for t in due]
    groups = [{"seeds": t.eval_seeds(), "recorder": t.recorder, "offset": t.recorded,
               "meta": {"train_episode": t.episode}} for t in due]
    sizes = [len(g["seeds"]) for g in groups]
    keys = list(due[0].algo.actor.out_keys)

    def act(td, env):
        parts, start = [], 0
        for (t, a), n in zip(acts, sizes):
            with t.streams():
                parts.append(a(td[start:start + n], env))
            start += n
        for key in keys:
            td.set(key, torch.cat([p.get(key) for p in parts], 0))
        return td

    def start_batch(seeds):  # each run's sampled policy gets its own slice's seeds
        start = 0
        for (_, a), n in zip(acts, sizes):
            if getattr(a, "start_batch", None) is not None:
                a.start_batch(seeds[start:start + n])
            start += n

    act.start_batch = start_batch

    results = run_episode_groups(lead._eval_env(sum(sizes)), act, groups, phase="eval")
    for t, eps in zip(due, results):
        t.recorded += len(eps)
        logs, sps = t.pending_eval
        t.pending_eval = None
        with t.streams():
            t._eval_point(logs, sps, t.progress, summary=summarise(eps))
        t.sps_t, t.sps_frames = time.perf_counter(), t.frames


def train_together(trainers: list[Trainer]) -> list[dict]:
    """The one training loop (module docstring), for one run or for a population of runs
    sharing one env (``ldpd.population``): each batch is split by run, and every run learns
    from its own part in its own random streams, exactly as it would alone."""
    lead = trainers[0]
    cfg = lead.cfg
    K, n_envs = len(trainers), int(cfg.env.num_envs)
    devices = {}
    if lead.device.type != "cpu":  # students on the GPU, the env wherever its backend runs
        devices = {"policy_device": lead.device, "env_device": lead.env.device,
                   "storing_device": lead.device}
    # a run of a population (own streams) acts in them even alone in it: the collector calls
    # its policy outside any run's streams, so a bare policy would draw from the process's
    policy = lead._policy() if lead.rng is None else PopulationPolicy(trainers, n_envs)
    collector = Collector(lead.env, policy,
                          frames_per_batch=K * n_envs * int(cfg.train.steps_per_batch),
                          total_frames=-1, auto_register_policy_transforms=False, **devices)
    start = time.perf_counter()
    deadline = (start + 60 * cfg.train.max_minutes) if cfg.train.max_minutes else None
    try:
        for t in trainers:  # after the collector's first reset, as the teacher counts it
            mode = str(t.cfg.train.progress) if K == 1 else "log"
            with t.streams():
                t.begin(Progress(int(t.cfg.train.episodes), mode, initial=t.episode,
                                 prefix="" if K == 1 else f"[{t.run_dir.name}] "))
        evaluate_due(trainers)
        for batch in collector:
            for k, t in enumerate(trainers):
                if not t.finished:
                    with t.streams():
                        t.learn(batch if K == 1 else batch[k * n_envs:(k + 1) * n_envs])
                    rec = record_transform(lead.env) if K > 1 and t.finished else None
                    if rec is not None:  # its envs go on stepping for the others
                        rec.close_group(k)
            evaluate_due(trainers)
            collector.update_policy_weights_()
            if all(t.finished for t in trainers) or (deadline and time.perf_counter() > deadline):
                break
    finally:
        collector.shutdown()
    results = []
    for t in trainers:
        with t.streams():
            results.append(t.end())
    return results


def warn_fallbacks(rate: float, model: str) -> None:
    if rate > 0.5:
        log.warning("%.0f%% of the teacher's decisions fell back to the Safety Checker (model "
                    "%s): the results show the fallback, not the model", 100 * rate, model)


def write_json(path: Path, obj) -> None:
    def clean(o):
        if isinstance(o, float) and math.isnan(o):
            return None
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, (np.floating, np.integer, np.bool_)):
            return clean(o.item())
        return o

    tmp = Path(str(path) + ".tmp")
    tmp.write_text(json.dumps(clean(obj), indent=2))
    tmp.replace(path)

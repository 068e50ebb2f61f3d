"""The one training loop every algorithm shares (collect -> advantage once -> epochs).

    for batch in Collector(env, policy):          # num_envs x steps_per_batch frames
        kl_weight = lambda(episode)                 # the teacher's share, 0 after teaching
        logs = algorithm.update(batch, kl_weight)   # TorchRL loss + lambda * KL(teacher||student)
        every eval_every episodes: evaluate, metrics.csv row, checkpoints last/best

A run directory holds ``.hydra/``, ``metrics.csv``, ``eval.json``, ``checkpoints/`` and
``mcap/``. ``resume=PATH`` continues a run from its last checkpoint.
"""

from __future__ import annotations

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
from torchrl.collectors import Collector

from ldpd.config import ExperimentConfigError, env_overrides
from ldpd.environment import make_env, make_policy, teacher_transform
from ldpd.evaluation import run_episodes, student_act, summarise
from ldpd.loggers import CSVLogger, Loggers, WandbLogger
from ldpd.record import RunRecorder
from ldpd.students.algorithms import make_algorithm
from ldpd.students.distill import kl_weight
from ldpd.students.networks import make_actor, make_critic
from ldpd.teacher.teacher import make_safety_checker
from ldpd.teacher.transform import make_teacher
from ldpd.vocab import ACTION_MASK, DONE, EPISODE, OBSERVATION, STATE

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
              backend: str | None = None, device: torch.device | str = "cpu"):
    """The run's env from its config (``ldpd.environment.make_env`` does the building)."""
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
                    device=str(device) if backend == "batched" else "cpu", **env_overrides(cfg))


def build_students(cfg, env, device: torch.device | str = "cpu"):
    obs_shape = tuple(env.observation_spec[OBSERVATION].shape[-2:])
    n_actions = int(env.observation_spec[ACTION_MASK].shape[-1])
    state_shape = tuple(env.observation_spec[STATE].shape[-2:])
    hidden = [int(h) for h in cfg.algo.hidden]
    actor = make_actor(obs_shape, n_actions, hidden).to(device)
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

    def __init__(self, total: int, mode: str, initial: int = 0):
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
            log.info(text)
        elif self.bar is not None:
            self.bar.write(text)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class Trainer:
    def __init__(self, cfg, run_dir: Path):
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        (self.run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
        seed_everything(int(cfg.seed), int(cfg.threads))
        quiet_libraries()
        self.device = resolve_device(str(cfg.device))
        self.teacher_cfg = cfg.teacher if cfg.teacher.kind != "none" else None
        record = None
        if cfg.record.enabled and int(cfg.record.train_every) > 0:
            record = {"run_dir": str(self.run_dir), "train_every": int(cfg.record.train_every),
                      "config": OmegaConf.to_container(cfg, resolve=True, enum_to_str=True),
                      "episodes_per_file": int(cfg.record.episodes_per_file)}
        teacher = None
        if self.teacher_cfg is not None:
            teacher = make_teacher(self.teacher_cfg, cfg.safety, int(cfg.seed))
            log.info("teacher: model %s%s", self.teacher_cfg.model,
                     f" at {self.teacher_cfg.api_base}" if self.teacher_cfg.api_base else "")
        self.env = build_env(cfg, int(cfg.env.num_envs), int(cfg.seed), teacher,
                             record=record, device=self.device)
        self.algo = build_students(cfg, self.env, self.device)
        # Evaluation is the paper's protocol (whole episodes on fixed seeds) on eval.backend
        # (default: the run's backend); the batched backend plays a point's episodes at once.
        self.eval_backend = str(cfg.eval.backend or cfg.env.backend)
        self._eval_envs: dict[int, object] = {}
        self.eval_env = self._eval_env(1)
        self.episode = 0
        self.frames = 0
        self.wall_offset = 0.0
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
        self.algo.load_state_dict(state["algo"])
        self.episode, self.frames = int(state["episode"]), int(state["frames"])
        self.wall_offset = float(state.get("wall_s", 0.0))
        self.best_reward = float(state.get("best_reward", -math.inf))
        self.recorded = int(state.get("recorded", 0))
        torch.set_rng_state(state["torch_rng"])
        np.random.set_state(state["numpy_rng"])
        # The env draws new episodes from a stream keyed on where the run stopped.
        self.env.set_seed(int(self.cfg.seed) + 7919 * self.episode)
        src = resolve_checkpoint(path).parent.parent / "metrics.csv"
        dst = self.run_dir / "metrics.csv"
        if src.exists() and src.resolve() != dst.resolve():
            lines = src.read_text().splitlines()
            keep = [lines[0]] + [l for l in lines[1:] if int(float(l.split(",")[0])) <= self.episode]
            dst.write_text("\n".join(keep) + "\n")
        log.info("resumed from %s at episode %d", path, self.episode)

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
        return kl_weight(self.episode, self.cfg.teaching.lambda0, int(self.cfg.teaching.episodes))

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
    def _policy(self):
        shield = None
        if self.cfg.safety.students:  # the students' own actions through the Safety Checker
            shield = make_safety_checker(self.cfg.safety, int(self.cfg.seed))
        return make_policy(self.algo.actor, self.env, execute=str(self.cfg.teaching.execute),
                           shield=shield)

    def _set_teaching(self) -> None:
        t = teacher_transform(self.env)
        if t is not None:
            t.active = self.kl_weight() > 0  # off after the teaching phase: no more LLM calls

    def train(self) -> dict:
        cfg = self.cfg
        total = int(cfg.train.episodes)
        n_envs = int(cfg.env.num_envs)
        self._t0 = time.perf_counter()
        progress = Progress(total, cfg.train.progress, initial=self.episode)
        devices = {}
        if self.device.type != "cpu":  # students on the GPU, the env wherever its backend runs
            devices = {"policy_device": self.device, "env_device": self.env.device,
                       "storing_device": self.device}
        collector = Collector(self.env, self._policy(),
                              frames_per_batch=n_envs * int(cfg.train.steps_per_batch),
                              total_frames=-1, auto_register_policy_transforms=False, **devices)
        next_eval = (self.episode // cfg.train.eval_every + 1) * cfg.train.eval_every
        deadline = (self._t0 + 60 * cfg.train.max_minutes) if cfg.train.max_minutes else None
        last_logs: dict = {}
        sps_t, sps_frames = time.perf_counter(), self.frames
        try:
            if self.episode == 0:
                self._eval_point(last_logs, 0.0, progress)
            for batch in collector:
                if self.episode >= total:
                    break
                w = self.kl_weight()  # the schedule at the start of this batch
                done = batch.get(("next", DONE)).squeeze(-1)
                finished = batch.get(("next", EPISODE))[done]
                self.episode += int(done.sum())
                self.frames += batch.numel()
                self.recent += [{"reward": float(r), "success": float(s)} for r, s in
                                zip(finished.get("reward").reshape(-1),
                                    finished.get("success").reshape(-1))]
                self.recent = self.recent[-50:]
                steps = {}
                if w > 0:  # teaching: more gradient steps per batch (see TeachingConfig)
                    steps = {"epochs": max(int(cfg.algo.epochs), int(cfg.teaching.update_epochs)),
                             "minibatches": max(int(cfg.algo.minibatches),
                                                int(cfg.teaching.update_minibatches))}
                    advice = teacher_transform(self.env)
                    if advice is not None:  # asynchronous labels: what has arrived by now
                        advice.fill(batch, float(cfg.teaching.label_wait_s))
                last_logs = self.algo.update(batch, kl_weight=w, **steps)
                if w > 0:
                    self._teaching_line(progress)
                self._set_teaching()
                last_logs["kl_weight"] = w
                collector.update_policy_weights_()
                now = time.perf_counter()
                sps = (self.frames - sps_frames) / max(now - sps_t, 1e-9)
                progress.update(min(self.episode, total), {"SPS": f"{sps:.0f}"})
                if self.episode >= next_eval or self.episode >= total:
                    self._eval_point(last_logs, sps, progress)
                    next_eval = (self.episode // cfg.train.eval_every + 1) * cfg.train.eval_every
                    sps_t, sps_frames = time.perf_counter(), self.frames
                if self.episode >= total or (deadline and time.perf_counter() > deadline):
                    break
        finally:
            collector.shutdown()
            progress.close()
        if self.episode < total:  # stopped by max_minutes: resumable, no final evaluation
            self.save("last")
            self.close()
            return {"stopped_at": self.episode}
        result = self.final_eval()
        self.close()
        return result

    def _eval_point(self, logs: dict, sps: float, progress: Progress) -> None:
        cfg = self.cfg
        k = int(cfg.train.eval_episodes)
        base = int(cfg.eval.interval_seed_offset)
        summary, _ = self.evaluate([base + i for i in range(k)], phase="eval")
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
        return t.stats() if t is not None else {}

    def _teaching_line(self, progress: Progress) -> None:
        """One line per batch while teaching: the teacher's requests, latency, fallbacks and
        the time the teaching phase still needs at this rate."""
        st = self._teacher_stats()
        taught = max(min(self.episode, int(self.cfg.teaching.episodes)), 1)
        per_ep = st.get("teacher/decide_s", 0.0) / taught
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
                  "density": str(cfg.density), "seed": int(cfg.seed), **summary}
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
        advice = teacher_transform(self.env)
        if advice is not None:
            advice.close()
        for env in (self.env, *self._eval_envs.values()):
            try:
                env.close()
            except Exception:  # noqa: BLE001 - closing is best effort at shutdown
                pass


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

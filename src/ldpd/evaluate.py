"""Evaluate a saved model, or let the teacher drive, on the 30 evaluation seeds.

    python -m ldpd.evaluate checkpoint=RUN_DIR_OR_PT [scenario=.. density=..]
    python -m ldpd.evaluate driver=expert|llm scenario=2 density=hard
    python -m ldpd.evaluate driver=random            # the random-policy baseline
    python -m ldpd.evaluate driver=dilu teacher.model=...   # DiLu-style: memory + reflection

Without scenario/density on the command line a checkpoint is evaluated where it was trained;
with them, elsewhere (the paper's cross-density table). Writes ``eval.json`` (and
``eval_episodes.json``) in its Hydra run directory and records the episodes to MCAP.
"""

from __future__ import annotations

import copy
import logging
import os
import sys
from pathlib import Path

os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")

import hydra  # noqa: E402
import torch  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig, OmegaConf, open_dict  # noqa: E402

from ldpd.config import (ExperimentConfigError, algo_config, check, conf_dir, env_overrides,  # noqa: E402
                         register)
from ldpd.dilu import DiLuConfig, DiLuDriver  # noqa: E402
from ldpd.schema import nested_config  # noqa: E402
from ldpd.envs.config import (COUNT_KEYS, OBSERVATION_KEYS, RUN_ENV_KEYS, ConfigError,  # noqa: E402
                              counts_traffic, run_env_value, traffic_counts)
from ldpd.evaluation import run_episodes, student_act, summarise  # noqa: E402
from ldpd.record import RunRecorder  # noqa: E402
from ldpd.teacher.llm import LLMSetupError  # noqa: E402
from ldpd.teacher.transform import make_teacher  # noqa: E402
from ldpd.trainer import (build_env, build_students, load_checkpoint, quiet_libraries,  # noqa: E402
                          resolve_device, seed_everything, warn_fallbacks, write_json)
from ldpd.vocab import (ACTION, ACTION_MASK, IDLE, TEACHER_ACTION, TEACHER_CORRECTED,  # noqa: E402
                        TEACHER_VALID)

register()
log = logging.getLogger("ldpd")
DRIVERS = ("expert", "llm", "dilu", "random")


def _overridden(keys: tuple[str, ...], overrides: list[str] | None = None) -> bool:
    """Whether the command line (``overrides``, default Hydra's) sets one of ``keys`` or a key
    under one (``env.overrides.obs_scale.v=40`` sets ``env.overrides.obs_scale``)."""
    if overrides is None:
        overrides = list(HydraConfig.get().overrides.task)
    paths = [o.split("=", 1)[0].lstrip("+~") for o in overrides]
    return any(p == k or p.startswith(k + ".") for p in paths for k in keys)


class TeacherDriver:
    """The teacher drives every CAV of every env of the batch (one ``decide_many``: an LLM gets
    one concurrent round over all of them); a slot without a usable answer cruises (IDLE). Its
    ``reasoning(b)`` is what the recorder shows with env b's frames."""

    def __init__(self, teacher):
        self.teacher = teacher
        self._reasoning: list[list[str]] = []

    def reasoning(self, b: int = 0) -> list[str] | None:
        return self._reasoning[b] if b < len(self._reasoning) else None

    def __call__(self, td, env):
        decisions = self.teacher.decide_many(env.scenes())
        shape = td.get(ACTION_MASK).shape[:-1]  # [A] for one env, [B, A] for a batch
        action = torch.stack([torch.as_tensor(d.action, dtype=torch.int64) for d in decisions])
        valid = torch.stack([torch.as_tensor(d.valid, dtype=torch.bool) for d in decisions])
        corrected = torch.stack([torch.as_tensor(d.corrected, dtype=torch.bool)
                                 for d in decisions])
        action, valid, corrected = (x.reshape(shape) for x in (action, valid, corrected))
        td.set(ACTION, torch.where(valid, action, torch.full_like(action, IDLE)))
        # what the recorder shows as the teacher's advice
        td.set(TEACHER_ACTION, action)
        td.set(TEACHER_VALID, valid)
        td.set(TEACHER_CORRECTED, corrected)
        self._reasoning = [list(d.reasoning) for d in decisions]
        return td


def random_act(seed: int):
    """Uniformly random valid actions (the learning check's baseline)."""
    gen = torch.Generator().manual_seed(seed)

    def act(td, env):
        mask = td.get(ACTION_MASK).float()
        pick = torch.multinomial(mask.reshape(-1, mask.shape[-1]), 1, generator=gen)
        td.set(ACTION, pick.reshape(mask.shape[:-1]))
        return td

    return act


def _llm_settings(cfg: DictConfig, allow_expert: bool = False) -> None:
    """``driver=llm`` drives with the ``llm`` teacher's settings (conf/teacher/llm.yaml: timeout,
    cache, ...), under whatever ``teacher.*`` the command line set, and needs a real model."""
    given = {o.split("=", 1)[0].lstrip("+~").split(".", 1)[1]
             for o in HydraConfig.get().overrides.task
             if o.lstrip("+~").startswith("teacher.")}
    chosen = cfg.teacher.kind == "llm"  # teacher=llm: its settings are already there
    if not chosen:
        defaults = OmegaConf.load(conf_dir() / "teacher" / "llm.yaml")
        for key, value in defaults.items():
            if key not in given:
                cfg.teacher[key] = value
        if allow_expert and "model" not in given:
            cfg.teacher.model = "ldpd_expert/v1"  # DiLu without an API key: the offline expert
    if str(cfg.teacher.model).split("/", 1)[0] == "ldpd_expert" and allow_expert:
        cfg.teacher.engine = "react"  # through the planner, where the memory goes
    elif str(cfg.teacher.model).split("/", 1)[0] == "ldpd_expert":
        raise ValueError(f"driver=llm with teacher.model={cfg.teacher.model}: that is the offline "
                         "expert (use driver=expert); give the LLM, e.g. teacher.model=openai/<name> "
                         "teacher.api_base=http://127.0.0.1:8080/v1")


def _eval_env(cfg: DictConfig, device):
    """The batched backend plays every seed at once (one env per seed); highway one by one,
    and so does DiLu (its memory grows from one episode to the next)."""
    if cfg.env.backend == "batched" and cfg.driver != "dilu":
        return build_env(cfg, len(cfg.eval.seeds), int(cfg.seed), backend="batched",
                         device=device)
    return build_env(cfg, 1, int(cfg.seed), backend=str(cfg.env.backend), device=device)


def _trained_method(trained: dict, deterministic: bool, remove_exited: bool) -> str:
    """The report's name of the checkpoint's method (``ldpd[teaching.extra_steps=kl]``): its
    training settings, with this evaluation's action choice, and this evaluation's episode end
    where it differs from the training's."""
    from ldpd.report import evaluated_apart, method_name

    cfg = copy.deepcopy(trained)
    cfg.setdefault("eval", {})["deterministic"] = deterministic
    return method_name(cfg) + evaluated_apart(trained, remove_exited)


def not_carried(trained_over: dict, now_over: dict) -> dict:
    """The checkpoint's ``env.overrides`` that this evaluation runs without or otherwise
    (traffic counts, reward weights: only the observation's keys, ``OBSERVATION_KEYS``, and the
    ``RUN_ENV_KEYS`` are taken from a checkpoint), so that a score in another env than the
    training's is said, not silent: ``{key: (trained value, this evaluation's or None)}``."""
    return {k: (v, now_over.get(k)) for k, v in trained_over.items()
            if k not in OBSERVATION_KEYS and k not in RUN_ENV_KEYS and now_over.get(k) != v}


def evaluate(cfg: DictConfig, run_dir: str) -> dict:
    if (cfg.checkpoint is None) == (cfg.driver is None):
        raise ValueError("give exactly one of checkpoint=PATH or driver=expert|llm")
    seed_everything(int(cfg.seed), int(cfg.threads))
    quiet_libraries()
    extra: dict = {}
    teacher = None
    if cfg.checkpoint is not None:
        state = load_checkpoint(cfg.checkpoint)
        trained = state["config"]
        if not _overridden(("scenario",)):
            cfg.scenario = trained["scenario"]
        if not _overridden(("density",)):
            cfg.density = trained["density"]
        for k in RUN_ENV_KEYS:  # the HVs it was trained among and its episode's end, whose
            if not _overridden((f"env.{k}", f"env.overrides.{k}")):  # defaults changed
                cfg.env[k] = run_env_value(trained, k)  # (docs/env.md)
        trained_over = (trained.get("env") or {}).get("overrides") or {}
        with open_dict(cfg.env.overrides):  # its actor reads observations made its way
            for k in OBSERVATION_KEYS:
                if k in trained_over and not _overridden((f"env.overrides.{k}",)):
                    cfg.env.overrides[k] = trained_over[k]
        cfg.algo = algo_config(trained["algo"])
        check(cfg)
        device = resolve_device(str(cfg.device))
        env = _eval_env(cfg, device)
        algo = build_students(cfg, env, device)
        try:
            algo.actor.load_state_dict(state["algo"]["actor"])
        except RuntimeError as e:  # e.g. env.overrides.obs_vehicles set apart from the training's
            shape = tuple(env.observation_spec["agents", "observation"].shape[-2:])
            raise ValueError(
                f"checkpoint {str(cfg.checkpoint)!r} does not fit this env's observation "
                f"{shape} (vehicles x features): it was trained with "
                + ", ".join(f"env.overrides.{k}={trained_over[k]!r}" for k in OBSERVATION_KEYS
                            if k in trained_over) + " (the rest at their defaults); "
                f"evaluate it with those ({str(e).splitlines()[0]})") from None
        act = student_act(algo.actor, bool(cfg.eval.deterministic), device)
        carried, reading = dict(trained_over), counts_traffic(trained)
        if reading not in (None, "paper") and cfg.env.traffic == reading:  # as env.traffic
            carried = {k: v for k, v in carried.items() if k not in COUNT_KEYS}
        apart = not_carried(carried, dict(cfg.env.overrides))
        if apart:
            log.warning("checkpoint %s was trained with %s; this evaluation runs %s (add the "
                        "training's values to the command to score it in its own env)",
                        cfg.checkpoint, ", ".join(f"env.overrides.{k}={v[0]}" for k, v in apart.items()),
                        ", ".join(f"env.overrides.{k}={v[1]}" for k, v in apart.items()))
        name = trained["algo"]["name"]
        extra = {"checkpoint": str(cfg.checkpoint), "trained_on": {
            "scenario": trained["scenario"], "density": trained["density"],
            **{k: run_env_value(trained, k) for k in RUN_ENV_KEYS},
            "episodes": int(state["episode"]), "seed": trained["seed"],
            "method": _trained_method(trained, bool(cfg.eval.deterministic),
                                      bool(env_overrides(cfg)["remove_exited"])),
            **({"env_overrides_not_applied": {k: v[0] for k, v in apart.items()}} if apart else {})}}
    else:
        if cfg.driver not in DRIVERS:
            raise ValueError(f"driver={cfg.driver!r}: allowed values are {', '.join(DRIVERS)}")
        if cfg.driver == "expert":
            cfg.teacher.kind, cfg.teacher.model = "expert", "ldpd_expert/v1"
        elif cfg.driver == "llm":
            _llm_settings(cfg)
        elif cfg.driver == "dilu":  # any model, the offline expert too; no Safety Checker
            _llm_settings(cfg, allow_expert=True)
            cfg.safety.teacher = False
        check(cfg)
        env = _eval_env(cfg, "cpu")
        if cfg.driver == "random":
            act = random_act(int(cfg.seed))
        else:
            teacher = make_teacher(cfg.teacher, cfg.safety, int(cfg.seed))
            log.info("driver: %s, model %s%s", cfg.driver, cfg.teacher.model,
                     f" at {cfg.teacher.api_base}" if cfg.teacher.api_base else "")
            if cfg.driver == "dilu":
                act = DiLuDriver(teacher, nested_config(cfg.dilu, DiLuConfig), Path(run_dir))
            else:
                act = TeacherDriver(teacher)
        name = f"driver_{cfg.driver}"
    recorder = None
    if cfg.record.enabled:
        recorder = RunRecorder(run_dir)
        recorder.start_run(OmegaConf.to_container(cfg, resolve=True, enum_to_str=True),
                           env.spec_road.to_dict())
    episodes = run_episodes(env, act, list(cfg.eval.seeds), recorder=recorder, phase="eval")
    if recorder is not None:
        recorder.close()
    result = {"algo": name, "scenario": int(cfg.scenario), "density": str(cfg.density),
              "seed": int(cfg.seed), "backend": str(cfg.env.backend),
              "deterministic": bool(cfg.eval.deterministic),
              "remove_exited": bool(env_overrides(cfg)["remove_exited"]),
              **traffic_counts(env_overrides(cfg)), **summarise(episodes),
              **extra}
    if teacher is not None:
        stats = teacher.stats_dict()
        # next to success: how much of the driving was the model's own answer
        result["model"] = str(cfg.teacher.model)
        result["fallback_rate"] = float(stats.get("teacher/fallback_rate", 0.0))
        warn_fallbacks(result["fallback_rate"], str(cfg.teacher.model))
        result["teacher"] = stats
    if isinstance(act, DiLuDriver):
        result["dilu"] = act.stats()
    write_json(os.path.join(run_dir, "eval.json"), result)
    write_json(os.path.join(run_dir, "eval_episodes.json"), episodes)
    return result


@hydra.main(config_path=str(conf_dir()), config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    run_dir = HydraConfig.get().runtime.output_dir
    try:
        result = evaluate(cfg, run_dir)
    except (ConfigError, ExperimentConfigError, FileNotFoundError, ValueError) as e:
        print(f"ldpd.evaluate: error: {e}", file=sys.stderr)
        sys.exit(2)
    except LLMSetupError as e:  # every request would fail the same way: stop, say why
        print(f"ldpd.evaluate: error: the driver's LLM ({e.category}): {e}", file=sys.stderr)
        sys.exit(2)
    log.info("eval.json: %s", result)
    return result


if __name__ == "__main__":
    main()

"""Evaluate a saved model, or let the teacher drive, on the 30 evaluation seeds.

    python -m ldpd.evaluate checkpoint=RUN_DIR_OR_PT [scenario=.. density=..]
    python -m ldpd.evaluate driver=expert|llm scenario=2 density=hard
    python -m ldpd.evaluate driver=random            # the random-policy baseline

Without scenario/density on the command line a checkpoint is evaluated where it was trained;
with them, elsewhere (the paper's cross-density table). Writes ``eval.json`` (and
``eval_episodes.json``) in its Hydra run directory and records the episodes to MCAP.
"""

from __future__ import annotations

import logging
import os
import sys

os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")

import hydra  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from ldpd.config import conf_dir, register  # noqa: E402

register()
log = logging.getLogger("ldpd")
DRIVERS = ("expert", "llm", "random")


def _overridden(keys: tuple[str, ...]) -> bool:
    from hydra.core.hydra_config import HydraConfig

    return any(o.split("=", 1)[0].lstrip("+~") in keys for o in HydraConfig.get().overrides.task)


def teacher_act(teacher):
    """The teacher drives every CAV; a slot without a usable answer cruises (IDLE)."""
    import torch

    def act(td, env):
        d = teacher.decide(env.env.scene())
        action = torch.as_tensor(d.action, dtype=torch.int64)
        valid = torch.as_tensor(d.valid, dtype=torch.bool)
        td.set(("agents", "action"), torch.where(valid, action, torch.ones_like(action)))
        # what the recorder shows as the teacher's advice
        td.set(("agents", "teacher_action"), action)
        td.set(("agents", "teacher_valid"), valid)
        td.set(("agents", "teacher_corrected"), torch.as_tensor(d.corrected, dtype=torch.bool))
        act.last_reasoning = list(d.reasoning)
        return td

    return act


def random_act(seed: int):
    """Uniformly random valid actions (the learning check's baseline)."""
    import torch

    gen = torch.Generator().manual_seed(seed)

    def act(td, env):
        mask = td.get(("agents", "action_mask")).float()
        td.set(("agents", "action"), torch.multinomial(mask, 1, generator=gen).squeeze(-1))
        return td

    return act


def evaluate(cfg: DictConfig, run_dir: str) -> dict:
    from ldpd.config import check
    from ldpd.evaluation import run_episodes, student_act, summarise
    from ldpd.trainer import (build_env, build_students, load_checkpoint, quiet_libraries,
                              seed_everything, write_json)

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
        cfg.algo = OmegaConf.merge(cfg.algo, trained["algo"])
        check(cfg)
        env = build_env(cfg, 1, int(cfg.seed), backend="highway")
        if cfg.env.backend == "batched":  # all seeds at once on the batched backend
            env = build_env(cfg, len(cfg.eval.seeds), int(cfg.seed), backend="batched")
        algo = build_students(cfg, env)
        algo.actor.load_state_dict(state["algo"]["actor"])
        act = student_act(algo.actor, bool(cfg.eval.deterministic))
        name = trained["algo"]["name"]
        extra = {"checkpoint": str(cfg.checkpoint), "trained_on": {
            "scenario": trained["scenario"], "density": trained["density"],
            "episodes": int(state["episode"]), "seed": trained["seed"]}}
    else:
        if cfg.driver not in DRIVERS:
            raise ValueError(f"driver={cfg.driver!r}: allowed values are {', '.join(DRIVERS)}")
        if cfg.driver == "expert":
            cfg.teacher.kind, cfg.teacher.model = "expert", "ldpd_expert/v1"
        elif cfg.driver == "llm":
            cfg.teacher.kind = "llm"
        check(cfg)
        env = build_env(cfg, 1, int(cfg.seed), backend="highway")
        if cfg.driver == "random":
            act = random_act(int(cfg.seed))
        else:
            from ldpd.teacher.transform import make_teacher

            teacher = make_teacher(cfg.teacher)
            act = teacher_act(teacher)
        name = f"driver_{cfg.driver}"
    recorder = None
    if cfg.env.backend == "batched":
        if cfg.checkpoint is None:
            raise ValueError("env.backend=batched evaluates checkpoints only (drivers run on "
                             "the highway backend)")
        from ldpd.evaluation import run_episodes_batched

        episodes = run_episodes_batched(env, act, list(cfg.eval.seeds))
        result = {"algo": name, "scenario": int(cfg.scenario), "density": str(cfg.density),
                  "seed": int(cfg.seed), "backend": "batched", **summarise(episodes), **extra}
        write_json(os.path.join(run_dir, "eval.json"), result)
        write_json(os.path.join(run_dir, "eval_episodes.json"), episodes)
        return result
    if cfg.record.enabled:
        from ldpd.record import RunRecorder

        recorder = RunRecorder(run_dir)
        recorder.start_run(OmegaConf.to_container(cfg, resolve=True), env.env.spec_road.to_dict())
    episodes = run_episodes(env, act, list(cfg.eval.seeds), recorder=recorder, phase="eval")
    if recorder is not None:
        recorder.close()
    result = {"algo": name, "scenario": int(cfg.scenario), "density": str(cfg.density),
              "seed": int(cfg.seed), **summarise(episodes), **extra}
    if teacher is not None:
        result["teacher"] = teacher.stats_dict()
    write_json(os.path.join(run_dir, "eval.json"), result)
    write_json(os.path.join(run_dir, "eval_episodes.json"), episodes)
    return result


@hydra.main(config_path=str(conf_dir()), config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    from hydra.core.hydra_config import HydraConfig

    from ldpd.config import ExperimentConfigError
    from ldpd.envs.config import ConfigError

    run_dir = HydraConfig.get().runtime.output_dir
    try:
        result = evaluate(cfg, run_dir)
    except (ConfigError, ExperimentConfigError, FileNotFoundError, ValueError) as e:
        print(f"ldpd.evaluate: error: {e}", file=sys.stderr)
        sys.exit(2)
    log.info("eval.json: %s", result)
    return result


if __name__ == "__main__":
    main()

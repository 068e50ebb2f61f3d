"""The experiment config: one schema per algorithm, the teacher / teaching / safety nodes, and
what a bad override gets (composed in-process with Hydra's compose API; no run)."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from ldpd import config as C
from ldpd.config import ExperimentConfigError, check

C.register()


@pytest.fixture(scope="module")
def hydra_conf():
    with initialize_config_dir(str(C.conf_dir()), version_base="1.3"):
        yield


def cfg_of(*overrides: str):
    return compose("config", overrides=list(overrides))


# ------------------------------------------------------------------ algorithms
# Today's defaults, written out: the same seed must keep giving the same results.
SHARED = dict(gamma=0.99, gae_lambda=0.95, entropy_coeff=0.01, critic_coeff=1.0,
              max_grad_norm=5.0, hidden=[128, 128], reward_scale=0.05, minibatches=1,
              reward_type="local", action_masking=True)
RMSPROP = dict(lr=5e-4, critic_lr=5e-4, rms_eps=1e-5, rms_alpha=0.99)
EXPECTED = {
    "maa2c": dict(SHARED, **RMSPROP, epochs=1, normalize_advantage=False),
    "ldpd": dict(SHARED, **RMSPROP, epochs=1, normalize_advantage=False),
    "mappo": dict(SHARED, **RMSPROP, epochs=4, normalize_advantage=True, clip_epsilon=0.2),
    "maacktr": dict(SHARED, epochs=1, normalize_advantage=False,
                    kfac=dict(lr=0.25, momentum=0.9, stat_decay=0.99, damping=1e-2,
                              kl_clip=1e-3, Ts=1, Tf=10)),
}


@pytest.mark.parametrize("name", list(EXPECTED))
def test_algo_option_picks_its_schema_with_todays_defaults(hydra_conf, name):
    cfg = cfg_of(f"algo={name}")
    assert OmegaConf.get_type(cfg.algo) is C.ALGORITHMS[name][0]
    got = OmegaConf.to_container(cfg.algo)
    assert got == {"name": name, **EXPECTED[name]}
    check(cfg)


def test_one_registry_names_config_and_algorithm():
    from ldpd.students import algorithms as A

    assert list(C.ALGORITHMS) == ["maa2c", "mappo", "maacktr", "ldpd"]
    assert [A.algorithm_class(n) for n in C.ALGORITHMS] == [A.MAA2C, A.MAPPO, A.MAACKTR, A.MAA2C]
    for name, (schema, _) in C.ALGORITHMS.items():
        assert schema().name == name
    assert not hasattr(C, "ALGOS") and getattr(A, "ALGORITHMS", C.ALGORITHMS) is C.ALGORITHMS
    with pytest.raises(ExperimentConfigError, match="maa2c, mappo, maacktr, ldpd"):
        A.algorithm_class("foo")


def test_defaults_live_in_the_dataclasses_only():
    """No algorithm YAML repeats (or contradicts) the schema's values."""
    assert not (C.conf_dir() / "algo").exists()


@pytest.mark.parametrize("override", ["algo.kfac.lr=1", "algo.clip_epsilon=0.3"])
def test_a_key_of_another_algorithm_fails(hydra_conf, override):
    with pytest.raises(ConfigCompositionException) as e:
        cfg_of("algo=maa2c", override)
    assert "algo." in str(e.value) and "MAA2CConfig" in str(e.value.__cause__)
    cfg_of("algo=maacktr" if "kfac" in override else "algo=mappo", override)  # its own: fine


def test_an_appended_key_fails_the_check_with_the_allowed_keys(hydra_conf):
    with pytest.raises(ExperimentConfigError, match=r"algo\.kfac: not a key of MAA2CConfig.*"
                                                   r"allowed: name, gamma"):
        check(cfg_of("+algo.kfac.lr=1"))
    with pytest.raises(ExperimentConfigError, match="teacher.foo"):
        check(cfg_of("+teacher.foo=1"))
    check(cfg_of("+env.overrides.terminate_on=never"))  # a free dict: the env checks it
    with pytest.raises(ExperimentConfigError, match="pick the algorithm with algo=NAME"):
        check(cfg_of("algo.name=mappo"))


def test_algo_config_reads_an_old_checkpoint():
    """Checkpoints written before the per-algorithm schemas carried every key."""
    old = {"name": "mappo", "gamma": 0.9, "lr": 1e-3, "epochs": 4, "clip_epsilon": 0.1,
           "normalize_advantage": True, "kfac": {"lr": 0.25}, "hidden": [64]}
    node = C.algo_config(old)
    assert OmegaConf.get_type(node) is C.MAPPOConfig
    assert node.gamma == 0.9 and node.clip_epsilon == 0.1 and list(node.hidden) == [64]
    assert "kfac" not in node
    with pytest.raises(Exception, match="kfac"):
        C.algo_config(old, strict=True)


# ------------------------------------------------------------------ teacher, teaching, safety
def test_every_teacher_key_is_settable_without_plus(hydra_conf):
    from ldpd.teacher.teacher import DEFAULTS

    cfg = cfg_of("teacher=expert", "teacher.temperature=0.5", "teacher.max_tokens=64",
                 "teacher.concurrency=2", "teacher.supports_tools=false",
                 "teacher.use_tools=false", "teacher.cache_mode=off",
                 "teacher.enhancer.tie_s=2.5", "teacher.enhancer.level_bounds=[1,2,3]",
                 "teacher.expert.min_gap=5", "teaching.episodes=7", "teaching.execute=student",
                 "safety.teacher=false", "safety.students=true", "safety.n_step=3",
                 "safety.seed=11", "safety.follow_up=repeat", "safety.margin_threshold=null")
    check(cfg)
    assert set(cfg.teacher) == {"kind", *DEFAULTS}
    assert cfg.teacher.use_tools is False and cfg.teacher.enhancer.tie_s == 2.5
    assert cfg.teaching.episodes == 7 and cfg.teaching.execute == "student"
    assert cfg.safety.students and not cfg.safety.teacher and cfg.safety.margin_threshold is None


def test_teacher_defaults_come_from_the_dataclasses():
    from ldpd.teacher.enhancer import EnhancerConfig
    from ldpd.teacher.expert import ExpertConfig
    from ldpd.teacher.teacher import DEFAULTS

    names = [f.name for f in dataclasses.fields(C.TeacherConfig)]
    assert list(DEFAULTS) == [n for n in names if n != "kind"]
    assert DEFAULTS["enhancer"] == {k: list(v) if isinstance(v, tuple) else v
                                    for k, v in dataclasses.asdict(EnhancerConfig()).items()}
    assert DEFAULTS["expert"] == dataclasses.asdict(ExpertConfig())
    # the settings the old Teacher.DEFAULTS had beyond the Hydra schema are now in it
    for key in ("supports_tools", "temperature", "max_tokens", "concurrency", "enhancer",
                "expert"):
        assert key in DEFAULTS
    assert (DEFAULTS["temperature"], DEFAULTS["max_tokens"], DEFAULTS["concurrency"]) == (0.0, 512, 16)


def test_choices_are_enums_matching_the_code_that_uses_them():
    from ldpd.sim.physics import FOLLOW_UPS
    from ldpd.teacher.llm import CACHE_MODES

    assert tuple(C.CacheMode) == CACHE_MODES and tuple(C.FollowUp) == FOLLOW_UPS
    assert [str(k) for k in C.TeacherKind] == ["none", "expert", "llm"]
    assert [str(k) for k in C.Execute] == ["teacher", "student"]


@pytest.mark.parametrize("override, words", [
    ("teacher.kind=oracle", ["teacher.kind", "none, expert, llm"]),
    ("teacher.cache_mode=sometimes", ["teacher.cache_mode", "readwrite, read, replay, off"]),
    ("teaching.execute=both", ["teaching.execute", "teacher, student"]),
    ("safety.follow_up=never", ["safety.follow_up", "idle, repeat"]),
    ("teacher.enhancer.tie_s=soon", ["teacher.enhancer.tie_s"]),
    ("safety_check=true", ["safety_check"]),
    ("teacher.episodes=3", ["teacher.episodes"]),
])
def test_bad_typed_override_names_key_and_choices(hydra_conf, override, words):
    with pytest.raises(ConfigCompositionException) as e:
        cfg_of(override)
    text = f"{e.value} {e.value.__cause__}"
    for w in words:
        assert w in text


@pytest.mark.parametrize("override, match", [
    ("teacher.use_tools=sometimes", "teacher.use_tools='sometimes': allowed values are auto, true, false"),
    ("teacher.epsilon=1.5", r"teacher.epsilon=1.5: must be in \[0, 1\)"),
    ("teacher.enhancer.ttcp_model=linear", "teacher.enhancer: ttcp_model='linear'"),
    ("safety.n_step=0", "safety.n_step=0: must be > 0"),
    ("safety.weights=[1,2]", "safety.weights"),
    ("teaching.update_epochs=0", "teaching.update_epochs=0: must be > 0"),
    ("teaching.lambda0=-1", "teaching.lambda0=-1.0: must be >= 0"),
    ("teaching.extra_steps=rl", "teaching.extra_steps='rl': allowed values are full, kl"),
    ("algo.reward_type=team", "algo.reward_type=.team.: allowed values are local, global, regional"),
    ("teacher.round_timeout_s=0", "teacher.round_timeout_s=0.0: must be > 0 or null"),
    ("teacher.straggler_factor=1", "teacher.straggler_factor=1.0: must be > 1 or null"),
    ("teacher.straggler_min_s=-1", "teacher.straggler_min_s=-1.0: must be >= 0"),
])
def test_bad_value_fails_the_check(hydra_conf, override, match):
    with pytest.raises(ExperimentConfigError, match=match):
        check(cfg_of(override))


def test_teacher_from_config_reaches_every_part(hydra_conf):
    from ldpd.teacher.teacher import Teacher

    cfg = cfg_of("teacher=expert", "seed=7", "teacher.use_tools=false", "teacher.epsilon=0.02",
                 "teacher.enhancer.tie_s=2.5", "teacher.expert.min_gap=5", "safety.n_step=3",
                 "teacher.max_turns=2", "teacher.temperature=0.25", "teacher.straggler_factor=3",
                 "teacher.straggler_min_s=0.5")
    t = Teacher.from_config(cfg.teacher, cfg.safety, int(cfg.seed))
    assert t.planner.use_tools is False and t.planner.max_turns == 2 and t.planner.n_step == 3
    assert t.epsilon == 0.02 and t.enhancer.cfg.tie_s == 2.5
    assert t.client.temperature == 0.25
    assert t.client.straggler_factor == 3.0 and t.client.straggler_min_s == 0.5
    assert t.checker is not None and t.checker.n_step == 3
    # the checker's priority noise is seeded with the run's seed (safety.seed unset)
    assert t.checker.rng.random() == np.random.default_rng(7).random()
    t = Teacher.from_config(cfg.teacher, OmegaConf.merge(cfg.safety, {"seed": 3, "teacher": False}))
    assert t.checker is None


def test_default_checkers_are_the_ones_before():
    """Teacher's checker: seed 0 (the run's default seed; it was always 0 before), horizon 5 and
    SafetyChecker's own defaults; the students' shield gets the same, seeded."""
    from ldpd.teacher.safety_checker import SafetyChecker
    from ldpd.teacher.teacher import Teacher, make_safety_checker

    sig = inspect.signature(SafetyChecker.__init__).parameters
    s = C.SafetyConfig()
    for name, p in sig.items():
        if name in ("self", "seed"):
            continue
        want = p.default
        got = getattr(s, name)
        assert (list(want) if isinstance(want, tuple) else want) == got, name
    before = SafetyChecker(n_step=5, seed=0)
    for chk in (Teacher({"model": "ldpd_expert/v1"}).checker, make_safety_checker(None, 0),
                make_safety_checker(C.SafetyConfig(students=True), seed=0)):
        assert vars(chk).keys() == vars(before).keys()
        for k, v in vars(before).items():
            if k != "rng":
                assert getattr(chk, k) == v, k
        assert chk.rng.random() == np.random.default_rng(0).random()


def test_teacher_dict_api_points_to_the_safety_config():
    from ldpd.teacher.teacher import Teacher

    with pytest.raises(ValueError, match="safety config"):
        Teacher({"safety_check": False})
    with pytest.raises(ValueError, match="unknown safety config keys"):
        Teacher({}, safety={"seeds": 1})
    with pytest.raises(ValueError, match="tie_ss"):
        Teacher({"enhancer": {"tie_ss": 1.0}}, safety={"teacher": False})


def test_default_env_has_the_lineages_hv_speeds(hydra_conf):
    """env.speed_limit=30 by default: the lanes' limit, which highway-env 1.12.1's IDM caps an
    HV's 25-27 m/s target at (the lineage's did not). The env a run builds gets it, an old
    command's env.overrides.speed_limit=30 agrees, and two different values are refused."""
    import gymnasium as gym

    from ldpd.envs import ConfigError

    cfg = cfg_of()
    assert cfg.env.speed_limit == 30.0 and C.env_overrides(cfg)["speed_limit"] == 30.0
    env = gym.make("ldpd/merge-v0", config=C.env_overrides(cfg)).unwrapped
    env.reset(seed=0)
    assert {lane.speed_limit for lane in env.road.network.lanes_list()} == {30.0}
    assert C.env_overrides(cfg_of("env.speed_limit=20"))["speed_limit"] == 20.0
    check(cfg_of("+env.overrides.speed_limit=30"))
    with pytest.raises(ExperimentConfigError,
                       match=r"env.overrides.speed_limit=20 disagrees with env.speed_limit=30.0: "
                             r"set env.speed_limit=20 instead"):
        check(cfg_of("+env.overrides.speed_limit=20"))
    with pytest.raises(ConfigError, match=r"speed_limit=-5.0: must be > 0"):
        check(cfg_of("env.speed_limit=-5"))


def test_the_episode_end_is_the_lineages_and_reaches_the_env(hydra_conf):
    """env.remove_exited=false by default (MARL_CAVs never removed a vehicle: its episodes run
    to the horizon unless a CAV crashes); the command's env.overrides agree or are refused."""
    cfg = cfg_of()
    assert cfg.env.remove_exited is False and C.env_overrides(cfg)["remove_exited"] is False
    assert C.env_overrides(cfg_of("env.remove_exited=true"))["remove_exited"] is True
    check(cfg_of("+env.overrides.remove_exited=false"))
    with pytest.raises(ExperimentConfigError,
                       match=r"env.overrides.remove_exited=True disagrees with "
                             r"env.remove_exited=False: set env.remove_exited=true instead"):
        check(cfg_of("+env.overrides.remove_exited=true"))


def test_the_episode_end_a_run_ran_with():
    """A config from before env.remove_exited ran with env.overrides.remove_exited or the env's
    own default: vehicles left at the road's end."""
    from ldpd.envs.config import run_env_value

    assert run_env_value({"env": {"remove_exited": False}}, "remove_exited") is False
    assert run_env_value({"env": {"overrides": {"remove_exited": False}}}, "remove_exited") is False
    assert run_env_value({"env": {"num_envs": 8}}, "remove_exited") is True
    with pytest.raises(KeyError, match="run-level env keys are speed_limit, remove_exited"):
        run_env_value({}, "duration")


def test_the_speed_limit_a_run_ran_with():
    """What ldpd.evaluate gives a checkpoint and ldpd.report a run directory: env.speed_limit,
    or for a config from before that key, env.overrides.speed_limit or highway-env's 20."""
    from ldpd.envs.config import run_env_value

    def run_speed_limit(c):
        return run_env_value(c, "speed_limit")

    assert run_speed_limit({"env": {"speed_limit": 30.0, "overrides": {}}}) == 30.0
    assert run_speed_limit({"env": {"num_envs": 8, "overrides": {"speed_limit": 30}}}) == 30.0
    assert run_speed_limit({"env": {"num_envs": 8}}) == 20.0
    assert run_speed_limit({}) == 20.0


def test_config_checks_do_not_load_torch():
    """The whole config layer (schemas, checks, the teacher's and DiLu's configs) is torch-free,
    so ``python -m ldpd.run`` refuses a bad override before torch and torchrl load (~1 s, not
    ~8): a fresh interpreter imports it and finds neither in sys.modules."""
    import subprocess
    import sys

    code = ("import sys, ldpd.config, ldpd.run; "
            "print(sorted(m for m in ('torch', 'torchrl', 'tensordict', 'litellm', 'highway_env') "
            "if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "[]"

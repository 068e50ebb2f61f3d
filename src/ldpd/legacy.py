"""What a run's config written before a key existed ran with, for the code that reads old run
directories and checkpoints (``ldpd.report``'s variant labels, ``resume=``'s same-run check).

``LEGACY``: dotted key -> the value an old config (a plain dict: config.yaml, a checkpoint's)
implies when it lacks the key. ``run_values(cfg)``: the config as {dotted key: value} with those
filled in.
"""

from __future__ import annotations

import functools

from ldpd.envs.config import RUN_ENV_KEYS, run_env_value


def get(cfg: dict, path: str):
    """``cfg``'s value at the dotted ``path``, None where it is missing."""
    v = cfg
    for part in path.split("."):
        if not isinstance(v, dict) or part not in v:
            return None
        v = v[part]
    return v


LEGACY = {
    # before train.update_schedule: one update per batch, which differs from the default only
    # with env.num_envs > 1
    "train.update_schedule": lambda cfg: "batch" if (get(cfg, "env.num_envs") or 1) > 1
    else "episode",
    # before eval.deterministic (sixth session) evaluations played the argmax
    "eval.deterministic": lambda cfg: True,
    # before env.speed_limit (fourth session) the lanes had highway-env's 20 m/s, and before
    # env.remove_exited (seventh) vehicles left at the road's end, and before env.traffic
    # (twenty-first) the counts were the paper's, unless env.overrides said otherwise
    **{f"env.{k}": functools.partial(run_env_value, key=k) for k in RUN_ENV_KEYS},
}


def flat_config(c: dict, prefix: str = "") -> dict:
    """A nested config as {dotted key: leaf value} (an empty dict is a leaf)."""
    out = {}
    for k, v in c.items():
        if isinstance(v, dict) and v:
            out.update(flat_config(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def run_values(cfg: dict) -> dict:
    """{dotted key: value} of a run's config, the ``LEGACY`` keys it lacks filled in."""
    out = flat_config(cfg)
    for key, implied in LEGACY.items():
        if out.get(key) is None:
            out[key] = implied(cfg)
    return out

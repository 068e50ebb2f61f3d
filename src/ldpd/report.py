"""The paper's tables and training curves from run directories, next to the paper's numbers.

    python -m ldpd.report RUN_DIR_OR_TREE... [--out results/report]

Reads every run directory under the given paths: training runs (``ldpd.run``: ``eval.json``,
``metrics.csv`` and the config in ``.hydra/config.yaml`` or ``config.yaml``) and evaluations
(``ldpd.evaluate``: drivers, and checkpoints tested on another density). A training run's
``eval_sampled.json`` or ``eval_argmax.json`` (its final checkpoint evaluated again with the
other action choice, ``experiments/eval_again.py``) is a second final evaluation of that run: a row of its own,
named by its ``eval.deterministic``, without a curve. Writes to ``--out``:

* ``REPORT.md``: Tables I-V in the paper's layout, each cell this platform's mean +- the 95%
  interval over seeds (Student's t, n - 1 degrees of freedom), n, and the paper's number;
* ``table1.csv`` ... ``table5.csv``: the same cells, one row each;
* ``fig4_reward.png`` / ``fig4_success.png``: Fig. 4's six panels, the evaluation reward (and
  success rate) against the training episode, per method: mean and 95% band over seeds;
  ``fig4_avg_speed.png`` / ``fig4_entropy.png``: the same for the evaluation speed and the
  students' policy entropy (where metrics.csv has them);
* ``ablations.csv`` and ``ablation_s{s}_{d}_{budget}_{reward,success}.png``: runs of a shorter
  budget (``train.episodes``, e.g. ``experiments/ablation_s1_hard.sh``) next to the first
  episodes of the same cell's runs in today's protocol, window by window (``ablations``).

A method is the algorithm's name (``ldpd`` is the paper's "Ours") plus the settings that make it
a variant (``VARIANT_KEYS``, e.g. ``ldpd[teaching.execute=student]``, and any ``algo.*`` key
off its algorithm's schema default, e.g. ``mappo[algo.epochs=1]``). A cell without runs says
``missing``, never 0.
"""

from __future__ import annotations

import argparse
import copy
import csv
import functools
import json
import math
import re
import sys
from pathlib import Path

import numpy as np

from ldpd.envs.config import COUNT_KEYS, RUN_ENV_KEYS, counts_traffic, run_env_value
from ldpd.legacy import LEGACY, get

SCENARIOS = (1, 2)
DENSITIES = ("easy", "medium", "hard")
METHODS = ("maa2c", "mappo", "maacktr", "ldpd")
#: settings that make a run a variant of its method (default values are not named)
VARIANT_KEYS = {"teaching.execute": "teacher", "teaching.lambda0": 10.0, "teaching.lambda_floor": 0.0,
                "teaching.lambda_floor_until": 0,
                "teaching.episodes": 2000, "teaching.labels": "sync", "teaching.extra_steps": "full",
                "teaching.update_epochs": 4, "teaching.update_minibatches": 4,
                "train.update_schedule": "batch", "env.num_envs": 8, "safety.students": False,
                "teacher.model": "ldpd_expert/v1", "teacher.query": "every",
                "teacher.expert.cruise_speed": 25.0, "teacher.expert.time_gap": 1.0,
                "env.speed_limit": 30.0, "env.remove_exited": False, "algo.reward_type": "local",
                "env.traffic": "paper", "algo.action_masking": True, "eval.deterministic": False,
                "eval.interval_seeds": "fixed"}

# ---------------------------------------------------------------------- the paper's numbers
# Table I: success rate (%) by scenario, model, density
PAPER_T1 = {
    1: {"GPT-3.5": (91, 69, 23), "GPT-4o": (98, 82, 58), "DiLu": (96, 77, 60),
        "Ours": (100, 96, 87)},
    2: {"GPT-3.5": (92, 72, 31), "GPT-4o": (100, 78, 30), "DiLu": (99, 82, 34),
        "Ours": (100, 81, 67)},
}
# Table II: (reward, collision, speed, PET) per (density, method, scenario)
PAPER_T2 = {
    ("easy", "maa2c"): {1: (67.52, 0.01, 28.14, 18.68), 2: (53.03, 0.02, 25.26, 19.97)},
    ("easy", "mappo"): {1: (30.31, 0.17, 23.65, 13.29), 2: (58.63, 0.09, 28.79, 19.61)},
    ("easy", "maacktr"): {1: (13.96, 0.27, 25.51, 11.08), 2: (-29.92, 0.51, 25.46, 7.97)},
    ("easy", "ldpd"): {1: (80.44, 0.00, 27.14, 19.07), 2: (75.15, 0.00, 27.70, 17.67)},
    ("medium", "maa2c"): {1: (16.85, 0.23, 23.96, 8.76), 2: (-1.58, 0.30, 25.17, 7.67)},
    ("medium", "mappo"): {1: (47.68, 0.09, 21.76, 9.33), 2: (2.35, 0.34, 22.65, 12.59)},
    ("medium", "maacktr"): {1: (0.07, 0.44, 23.48, 7.48), 2: (-14.99, 0.43, 25.64, 8.27)},
    ("medium", "ldpd"): {1: (56.91, 0.04, 24.11, 7.16), 2: (35.97, 0.19, 26.07, 7.40)},
    ("hard", "maa2c"): {1: (17.76, 0.30, 22.29, 7.01), 2: (-0.64, 0.53, 22.63, 4.37)},
    ("hard", "mappo"): {1: (-37.03, 0.81, 25.29, 4.05), 2: (-35.55, 0.96, 22.66, 4.18)},
    ("hard", "maacktr"): {1: (-12.47, 0.65, 20.65, 5.74), 2: (-25.11, 0.51, 25.50, 9.28)},
    ("hard", "ldpd"): {1: (36.87, 0.13, 21.98, 5.88), 2: (14.33, 0.33, 23.11, 4.00)},
}
T2_METRICS = (("reward", "Evaluation Reward"), ("collision_rate", "Collision Rate"),
              ("avg_speed", "Average Speed"), ("avg_pet", "Average PET"))
# Table III: success (%) of the teacher and the students
PAPER_T3 = {1: {"Teacher": (98, 82, 58), "Students": (100, 96, 87)},
            2: {"Teacher": (100, 78, 30), "Students": (100, 81, 67)}}
# Tables IV/V: cross-density tests of LDPD: (trained, applied) -> scenario -> (reward, collision)
PAPER_T4 = {("hard", "easy"): {1: (62.66, 0.02), 2: (46.18, 0.13)},
            ("hard", "medium"): {1: (51.16, 0.07), 2: (70.78, 0.00)},
            ("medium", "easy"): {1: (69.31, 0.00), 2: (61.64, 0.02)}}

# two-sided 95% Student t quantiles by degrees of freedom (1..30; beyond: normal)
_T95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
        2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
        2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def mean_ci(values) -> tuple[float, float, int]:
    """(mean, half-width of the 95% interval, n); the half-width is NaN for n = 1."""
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], dtype=float)
    n = int(v.size)
    if n == 0:
        return float("nan"), float("nan"), 0
    if n == 1:
        return float(v[0]), float("nan"), 1
    t = _T95[n - 2] if n - 1 <= len(_T95) else 1.96
    return float(v.mean()), float(t * v.std(ddof=1) / math.sqrt(n)), n


# ---------------------------------------------------------------------- reading runs
def _config(d: Path) -> dict | None:
    import yaml

    for p in (d / ".hydra" / "config.yaml", d / "config.yaml"):
        if p.exists():
            return yaml.safe_load(p.read_text())
    return None


ENV_KEYS = tuple(f"env.{k}" for k in RUN_ENV_KEYS)


def variant_suffix(cfg: dict, name: str) -> str:
    """``[key=value,...]`` of the settings (``VARIANT_KEYS``, any ``env.overrides``) in which a
    run differs from the defaults; "" for none. A driver (``driver_*``) is a variant only by
    the env and the expert's settings (an LLM driver's model has its own rows)."""
    extra = []
    driver = name.startswith("driver_")
    for key, default in VARIANT_KEYS.items():
        if key in ENV_KEYS:  # the HVs' speed, the episode's end: every run's and driver's env
            applies = True
        elif driver:  # a driver trains nothing: only the expert it runs can differ
            applies = key.startswith("teacher.expert.")
        else:  # the teacher's settings mean nothing without one
            applies = name == "ldpd" or not key.startswith(("teacher.", "teaching."))
        if not applies:
            continue
        v = get(cfg, key)
        if v is None and key in LEGACY:
            v = LEGACY[key](cfg)
        if key == "env.traffic":  # also the same counts given one by one (counts_traffic)
            v = run_env_value(cfg, "traffic")
        if key == "train.update_schedule" and get(cfg, "env.num_envs") == 1:
            continue  # with one env both schedules are one update per episode
        if v is not None and v != default:
            extra.append(f"{key}={v}")
    if not driver:  # the algorithm's own hyperparameters (algo.epochs, algo.lr, algo.kfac.lr...)
        extra += [f"{k}={v}" for k, v in _algo_changes(cfg, name) if k not in VARIANT_KEYS]
    # any other change to the env itself (e.g. env.overrides.duration=10) is another experiment
    overrides = dict(get(cfg, "env.overrides") or {})
    if counts_traffic(cfg) not in (None, "paper"):  # named as env.traffic above
        overrides = {k: v for k, v in overrides.items() if k not in COUNT_KEYS}
    extra += [f"env.{k}={overrides[k]}" for k in sorted(overrides) if k not in RUN_ENV_KEYS]
    return f"[{','.join(extra)}]" if extra else ""


@functools.lru_cache(maxsize=None)  # one schema per algorithm, read for every run
def _algo_defaults(name: str) -> dict:
    """``{"algo.KEY": default}`` of an algorithm's schema, nested nodes flattened."""
    from dataclasses import asdict

    from ldpd.students.config import ALGORITHMS

    def flat(d: dict, prefix: str) -> dict:
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out

    return flat(asdict(ALGORITHMS[name][0]()), "algo.") if name in ALGORITHMS else {}


def _algo_changes(cfg: dict, name: str) -> list[tuple[str, object]]:
    """The keys of ``algo`` where a run's config differs from its algorithm's schema default
    (keys the run's config lacks, from before the key existed, are the default). Without this
    a MAPPO run with ``algo.epochs=1`` would be counted as a seed of the default MAPPO."""
    out = []
    for key, default in _algo_defaults(name).items():
        v = get(cfg, key)
        if key != "algo.name" and v is not None and v != default:
            out.append((key, v))
    return out


def method_name(cfg: dict) -> str:
    name = str(get(cfg, "algo.name"))
    return name + variant_suffix(cfg, name)


#: a training run's final checkpoint evaluated again with the other action choice
#: (``experiments/eval_again.py``: sampled actions for a run evaluated with argmax ones, argmax
#: for a sampled one); ``eval_again_*.json``: with another setting (``--set``)
AGAIN = ("eval_sampled.json", "eval_argmax.json")


def evaluated_apart(cfg: dict, remove_exited: bool | None) -> str:
    """`` (evaluated with env.remove_exited=False)`` where an evaluation ran the env otherwise
    than its run (``cfg``) trained in (a checkpoint scored in the lineage's episode), else ""
    (also for an evaluation that did not record it: None)."""
    if remove_exited is None or bool(remove_exited) == run_env_value(cfg, "remove_exited"):
        return ""
    return f" (evaluated with env.remove_exited={bool(remove_exited)})"


def _again_run(run: dict, path: Path) -> dict:
    """The run once more, with its final evaluation from ``path`` and named by that
    evaluation's ``eval.deterministic`` (and its env's end, where it differs from the run's).
    No curve: its interval evaluations were not redone."""
    try:
        result = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e})") from None
    cfg = copy.deepcopy(run["cfg"])
    cfg.setdefault("eval", {})["deterministic"] = bool(
        result.get("deterministic", path.name == "eval_argmax.json"))
    name = str(get(cfg, "algo.name"))
    method = (name + variant_suffix(cfg, name) + evaluated_apart(run["cfg"], result.get("remove_exited"))
              if run["cfg"] else run["method"])
    return {**run, "eval": result, "cfg": cfg, "curve": None, "heldout": None,
            "final_from": path.name, "method": method}


def _again_files(d: Path) -> list[Path]:
    """A run's evaluations again (``AGAIN``, then ``eval_again_*.json`` in name order)."""
    return [d / n for n in AGAIN if (d / n).exists()] + sorted(d.glob("eval_again_*.json"))


def _heldout(d: Path) -> tuple[int, dict] | None:
    """The run's final checkpoint on the most held-out seeds (``eval_heldout_N.json``, made by
    ``experiments/eval_again.py --held-out N``): (N, its evaluation), or None."""
    found = []
    for p in d.glob("eval_heldout_*.json"):
        n = p.stem.rsplit("_", 1)[-1]
        if n.isdigit():
            try:
                found.append((int(n), json.loads(p.read_text())))
            except json.JSONDecodeError as e:
                raise ValueError(f"{p}: not JSON ({e})") from None
    return max(found, key=lambda f: f[0]) if found else None


def load_runs(paths) -> list[dict]:
    """Every run directory (one with an eval.json) under ``paths``."""
    runs = []
    seen = set()
    for root in map(Path, paths):
        if not root.exists():
            raise FileNotFoundError(f"{root}: no such run directory")
        for ev in sorted(root.rglob("eval.json")):
            d = ev.parent
            if d.resolve() in seen:
                continue
            seen.add(d.resolve())
            try:
                result = json.loads(ev.read_text())
            except json.JSONDecodeError as e:
                raise ValueError(f"{ev}: not JSON ({e})") from None
            cfg = _config(d) or {}
            kind = "train" if (d / "metrics.csv").exists() else "eval"
            run = {"dir": d, "eval": result, "cfg": cfg, "kind": kind,
                   "scenario": int(result.get("scenario", cfg.get("scenario", 0))),
                   "density": str(result.get("density", cfg.get("density", ""))),
                   "seed": result.get("seed", cfg.get("seed"))}
            if kind == "train":
                run["method"] = method_name(cfg) if cfg else str(result.get("algo"))
                with (d / "metrics.csv").open() as f:
                    run["curve"] = list(csv.DictReader(f))
                run["heldout"] = _heldout(d)
            else:
                algo = str(result.get("algo"))  # driver_expert, driver_llm, maa2c...
                run["method"] = algo + (variant_suffix(cfg, algo) if cfg else "")
                trained = result.get("trained_on")
                if isinstance(trained, dict) and trained.get("method"):
                    run["method"] = str(trained["method"])  # a checkpoint: its training's name
            runs.append(run)
            if kind == "train":
                runs += [_again_run(run, p) for p in _again_files(d)]
    # runs of several budgets in one report: each budget but the largest is its own row (one
    # budget, e.g. all of a reproduce at budget=quarter, needs no label)
    budgets = {get(r["cfg"], "train.episodes") for r in runs if r["kind"] == "train"}
    budgets.discard(None)
    if len(budgets) > 1:
        top = max(budgets)
        for r in runs:
            n = get(r["cfg"], "train.episodes") if r["kind"] == "train" else None
            if n is not None and n != top:
                m = r["method"]
                tag = f"train.episodes={n}"
                r["method"] = m[:-1] + f",{tag}]" if m.endswith("]") else f"{m}[{tag}]"
    # one training run per method, cell and seed: a repeat (e.g. the same run made again in a
    # population) would count a seed twice; the first in path order is kept, the rest listed
    seen_keys: dict = {}
    for run in runs:
        if run["kind"] != "train":
            continue
        key = (run["method"], run["scenario"], run["density"], run["seed"])
        if key in seen_keys:
            run["kind"] = "duplicate"
            run["duplicate_of"] = seen_keys[key]
        else:
            seen_keys[key] = run["dir"]
    return runs


# ---------------------------------------------------------------------- cells
def _fmt(m: float, ci: float, n: int, pct: bool = False, digits: int = 2) -> str:
    if n == 0:
        return "missing"
    if pct:  # a rate as a percentage
        return f"{100 * m:.0f}%" + (f" ± {100 * ci:.0f}" if n > 1 else "") + f" (n={n})"
    return f"{m:.{digits}f}" + (f" ± {ci:.{digits}f}" if n > 1 else "") + f" (n={n})"


def _cell(runs, key: str, pct: bool = False) -> tuple[str, tuple[float, float, int]]:
    stats = mean_ci([r["eval"].get(key) for r in runs])
    return _fmt(*stats, pct=pct), stats


def _select(runs, **kw) -> list[dict]:
    return [r for r in runs if all(r.get(k) == v for k, v in kw.items())]


def table2(runs) -> tuple[list[str], list[dict]]:
    train = [r for r in runs if r["kind"] == "train"]
    # every method and variant present (a variant: the settings in brackets; the paper's
    # number is its method's)
    methods = sorted({r["method"] for r in train},
                     key=lambda m: (METHODS.index(m.split("[")[0]) if m.split("[")[0] in METHODS
                                    else 9, m))
    for m in METHODS:
        if m not in methods:
            methods.append(m)
    lines = ["| Difficulty | Model | " + " | ".join(f"{label} Sce-{s}" for _, label in T2_METRICS
                                                for s in SCENARIOS) + " |",
             "|---|---|" + "---|" * (len(T2_METRICS) * 2)]
    rows = []
    for d in DENSITIES:
        # the paper's own row stands in for a method only where none of its variants has runs
        # here (a report of one protocol names every method by it: maa2c[env.traffic=lineage])
        shown = {r["method"].split("[")[0] for r in train if r["density"] == d}
        for m in methods:
            if m in METHODS and m in shown and not _select(train, method=m, density=d):
                continue
            cells = []
            for key, _ in T2_METRICS:
                for s in SCENARIOS:
                    sel = _select(train, method=m, scenario=s, density=d)
                    text, (mean, ci, n) = _cell(sel, key)
                    paper = PAPER_T2.get((d, m.split("[")[0]), {}).get(s)
                    p = paper[[k for k, _ in T2_METRICS].index(key)] if paper else None
                    cells.append(f"{text} / {p:.2f}" if p is not None else text)
                    rows.append({"table": 2, "density": d, "method": m, "scenario": s,
                                 "metric": key, "mean": mean, "ci95": ci, "n": n, "paper": p})
            if all(c.startswith("missing") for c in cells) and m not in METHODS:
                continue  # a variant without runs at this density
            lines.append(f"| {d} | {'Ours (ldpd)' if m == 'ldpd' else m} | " + " | ".join(cells) + " |")
    return lines, rows


def _success_rows(label: str, sel_by_density, paper: tuple | None, s: int, table: int):
    cells, rows = [], []
    for i, d in enumerate(DENSITIES):
        sel = sel_by_density(d)
        mean, ci, n = mean_ci([r["eval"].get("success_rate") for r in sel])
        text = _fmt(mean, ci, n, pct=True)
        p = paper[i] if paper else None
        cells.append(f"{text} / {p}%" if p is not None else text)
        rows.append({"table": table, "scenario": s, "model": label, "density": d,
                     "mean": mean, "ci95": ci, "n": n, "paper": p})
    return cells, rows


def _ldpd_methods(runs) -> list[str]:
    """LDPD and each of its variants that has training runs (``ldpd`` alone when none has)."""
    found = sorted({r["method"] for r in runs if r["kind"] == "train"
                    and r["method"].split("[")[0] == "ldpd"})
    return found or ["ldpd"]


def _expert_methods(evals) -> list[str]:
    """The expert driver and each of its variants that has runs (``driver_expert`` alone when
    none has)."""
    found = sorted({r["method"] for r in evals if r["method"].split("[")[0] == "driver_expert"})
    return found or ["driver_expert"]


def _driver_label(method: str) -> str:
    return "driver=" + method[len("driver_"):]


def table1(runs) -> tuple[list[str], list[dict]]:
    """Success rates: LLM drivers by model name, the expert, DiLu, the LDPD students."""
    lines = ["| Scenario | Model | Easy | Medium | Hard |", "|---|---|---|---|---|"]
    rows = []
    evals = [r for r in runs if r["kind"] == "eval"]
    models = sorted({str(r["eval"].get("model")) for r in evals if r["method"] == "driver_llm"})
    for s in SCENARIOS:
        entries = [(f"LLM driver {m}", lambda d, m=m: [r for r in evals if r["method"] ==
                                                       "driver_llm" and r["eval"].get("model")
                                                       == m and r["scenario"] == s and
                                                       r["density"] == d], None)
                   for m in models]
        entries += [("GPT-3.5 (paper)", lambda d: [], PAPER_T1[s]["GPT-3.5"]),
                    ("GPT-4o (paper)", lambda d: [], PAPER_T1[s]["GPT-4o"]),
                    *[(f"offline expert ({_driver_label(m)})",
                       lambda d, m=m: _select(evals, method=m, scenario=s, density=d), None)
                      for m in _expert_methods(evals)]]
        # DiLu: a row per env variant (as the expert's) and model
        dilu = sorted({(r["method"], str(r["eval"].get("model"))) for r in evals
                       if r["method"].split("[")[0] == "driver_dilu"}) \
            or [("driver_dilu", "(any model)")]
        entries += [(f"DiLu-style ({_driver_label(v)}, {m})",
                     lambda d, v=v, m=m: [r for r in _select(evals, method=v, scenario=s,
                                                             density=d)
                                          if str(r["eval"].get("model")) == m],
                     PAPER_T1[s]["DiLu"]) for v, m in dilu]
        entries += [(f"Ours: LDPD students ({m})",
                     lambda d, m=m: _select(runs, method=m, kind="train", scenario=s, density=d),
                     PAPER_T1[s]["Ours"]) for m in _ldpd_methods(runs)]
        for label, sel, paper in entries:
            cells, rs = _success_rows(label, sel, paper, s, 1)
            rows += rs
            lines.append(f"| {s} | {label} | " + " | ".join(cells) + " |")
    return lines, rows


def table3(runs) -> tuple[list[str], list[dict]]:
    lines = ["| Scenario | Role | Easy | Medium | Hard |", "|---|---|---|---|---|"]
    rows = []
    evals = [r for r in runs if r["kind"] == "eval"]
    for s in SCENARIOS:
        for label, sel, paper in (
                *[(f"Teacher ({_driver_label(m)})",
                   lambda d, m=m: _select(evals, method=m, scenario=s, density=d),
                   PAPER_T3[s]["Teacher"]) for m in _expert_methods(evals)],
                *[(f"Students ({m})",
                   lambda d, m=m: _select(runs, method=m, kind="train", scenario=s, density=d),
                   PAPER_T3[s]["Students"]) for m in _ldpd_methods(runs)]):
            cells, rs = _success_rows(label, sel, paper, s, 3)
            rows += rs
            lines.append(f"| {s} | {label} | " + " | ".join(cells) + " |")
    return lines, rows


def table4(runs) -> tuple[list[str], list[dict]]:
    """Cross-density tests: LDPD checkpoints evaluated on another density (ldpd.evaluate), one
    group of rows per LDPD variant (the default first)."""
    lines = ["| Model | Original level | Applied level | Reward Sce-1 | Reward Sce-2 | "
             "Collision Sce-1 | Collision Sce-2 |", "|---|---|---|---|---|---|---|"]
    rows = []
    cross = [r for r in runs if r["kind"] == "eval" and "trained_on" in r["eval"]
             and r["method"].split("[")[0] == "ldpd"]
    # the paper's rows alone (all missing) only where no variant has a cross-density test
    methods = sorted({r["method"] for r in cross} or {"ldpd"}, key=lambda m: (m != "ldpd", m))
    for method in methods:
        for (orig, applied), paper in PAPER_T4.items():
            cells = []
            for key, idx in (("reward", 0), ("collision_rate", 1)):
                for s in SCENARIOS:
                    sel = [r for r in cross if r["method"] == method and r["scenario"] == s
                           and r["density"] == applied
                           and r["eval"]["trained_on"].get("density") == orig]
                    text, (mean, ci, n) = _cell(sel, key)
                    p = paper[s][idx]
                    cells.append(f"{text} / {p:.2f}")
                    rows.append({"table": 4, "method": method, "trained": orig,
                                 "applied": applied, "scenario": s, "metric": key, "mean": mean,
                                 "ci95": ci, "n": n, "paper": p})
            label = "Ours (ldpd)" if method == "ldpd" else method
            lines.append(f"| {label} | {orig} | {applied} | " + " | ".join(cells) + " |")
    return lines, rows


# ---------------------------------------------------------------------- curves
def _window_mean(curve, lo: int, hi: int, key: str = "eval_reward") -> float:
    """Mean of ``key`` over the evaluation points of episodes lo < e <= hi (0 <= e for lo = 0)."""
    vals = [float(row[key]) for row in curve if row.get(key) not in (None, "")
            and (lo < float(row["episode"]) or lo == 0) and float(row["episode"]) <= hi]
    return float(np.mean(vals)) if vals else float("nan")


def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over ``window`` evaluation points (3 episodes each: one point is noise)."""
    if window <= 1 or y.size == 0:
        return y
    c = np.cumsum(np.insert(np.nan_to_num(y), 0, 0.0))
    n = np.minimum(np.arange(1, y.size + 1), window)
    return (c[1:] - c[np.maximum(np.arange(1, y.size + 1) - window, 0)]) / n


#: variant keys that set the protocol every method of a comparison shares (the env, the
#: evaluation, the update schedule, the budget); other keys make a variant of the method
PROTOCOL_KEYS = ("env.", "eval.", "train.")
#: variant keys that make a run another configuration of LDPD (its teacher and teaching), not
#: another method: such runs stand for LDPD in Fig. 4
METHOD_KEYS = ("teaching.", "teacher.", "safety.")


#: a variant's items are ``key=value`` joined by commas; a value may hold commas itself (a
#: list override), so an item starts only where a dotted key and its "=" follow the comma
_ITEM = re.compile(r",(?=[A-Za-z_][\w]*\.[\w.]+=)")


def _items(method: str) -> list[str]:
    """The ``key=value`` items of ``name[...]`` ([] for a plain name)."""
    if "[" not in method:
        return []
    return _ITEM.split(method[method.index("[") + 1:method.rindex("]")])


def split_method(method: str) -> tuple[str, str]:
    """``method`` (``name[key=value,...]``) as (the method and its own settings, the
    protocol's settings): ``("maa2c[algo.reward_type=global]", "env.remove_exited=True")``."""
    if "[" not in method or "(" in method:
        return method, ""
    own, proto = [], []
    for item in _items(method):
        (proto if item.startswith(PROTOCOL_KEYS) else own).append(item)
    name = method[:method.index("[")]
    return (f"{name}[{','.join(own)}]" if own else name), ",".join(proto)


def in_fig4(method: str, protocol: str = "") -> bool:
    """Whether a run named ``method`` is one of Fig. 4's methods in ``protocol`` (today's:
    ""): no variant but the protocol's, or LDPD settings only (``METHOD_KEYS``). A run in
    another env, evaluation, schedule or budget, or with another baseline setting, is drawn
    with its cell's variants."""
    if "(" in method:  # evaluated apart: no curve of its own
        return False
    own, proto = split_method(method)
    return proto == protocol and all(i.startswith(METHOD_KEYS) for i in _items(own))


def fig4_protocol(runs) -> str:
    """The protocol Fig. 4 draws: today's where any run has it, else the one most runs share
    (a report of one smoke reproduction: its own)."""
    count: dict[str, int] = {}
    for r in runs:
        proto = split_method(r["method"])[1]
        count[proto] = count.get(proto, 0) + 1
    if not count or "" in count:
        return ""
    return max(sorted(count), key=lambda k: count[k])


def in_main(run: dict, protocol: str) -> bool:
    """Whether a run's rows go in the main tables (``protocol``'s, as Fig. 4): a training run
    or a checkpoint's evaluation by ``in_fig4``; a driver also in today's env (a driver has no
    schedule or budget, so a smoke reproduction's teacher is its teacher)."""
    m = run["method"]
    return in_fig4(m, protocol) or (m.startswith("driver_") and in_fig4(m, ""))


def _panel(ax, train, key: str, window: int, colour, handles) -> None:
    """One cell's curves: per method the mean over seeds of each seed's smoothed curve
    (interpolated onto one grid) and its 95% band; ``handles`` collects the legend."""
    import matplotlib.ticker

    for m in sorted({r["method"] for r in train}):
        rs = [r for r in train if r["method"] == m]
        xs = [np.array([float(row["episode"]) for row in r["curve"]]) for r in rs]
        ys = [np.array([float(row[key]) if row.get(key) not in (None, "") else np.nan
                        for row in r["curve"]]) for r in rs]
        end = min(x[-1] for x in xs)
        grid = np.linspace(0, end, max(2, min(len(x) for x in xs)))
        stack = np.stack([np.interp(grid, x, _smooth(y, window)) for x, y in zip(xs, ys)])
        mean = stack.mean(0)
        (line,) = ax.plot(grid, mean, color=colour[m])
        handles.setdefault(m, (line, []))[1].append(len(rs))
        if len(rs) > 1:
            n = len(rs)
            half = _T95[n - 2] * stack.std(0, ddof=1) / math.sqrt(n)
            ax.fill_between(grid, mean - half, mean + half, alpha=0.12, color=colour[m])
    if train:
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(
            lambda v, _: f"{v / 1000:.0f}k" if v else "0"))
    ax.set_xlabel(f"training episode (mean of the last {window} points)")
    ax.set_ylabel(key.replace("_", " "))
    if not train:
        ax.text(0.5, 0.5, "missing", ha="center", va="center", transform=ax.transAxes)


def _legend(ax, handles) -> None:
    """One panel's legend: each method with its number of seeds."""
    ax.legend([h for h, _ in handles.values()],
              [f"{m} (n={ns[0]})" for m, (_, ns) in handles.items()], fontsize=6, loc="best",
              framealpha=0.6)


def _legend_labels(runs, width: int = 95) -> list[str]:
    """Legend lines of one panel's methods in ``_panel``'s order (sorted), each with its number
    of seeds, wrapped at the settings' commas."""
    import textwrap

    out = []
    for m in sorted({r["method"] for r in runs}):
        n = sum(r["method"] == m for r in runs)
        out.append("\n  ".join(textwrap.wrap(f"{m.replace(',', ', ')} (n={n})", width)))
    return out


def _colours(methods):
    import matplotlib.pyplot as plt

    cmap = plt.get_cmap("tab20" if len(methods) > 10 else "tab10")
    return {m: cmap(k % cmap.N) for k, m in enumerate(sorted(methods))}  # one per method


def _with_curve(runs, key: str) -> list[dict]:
    return [r for r in runs if r["kind"] == "train" and r.get("curve") and key in r["curve"][0]]


def _key_name(key: str) -> str:
    return key.replace("eval_", "").replace("_rate", "")


def curves(runs, out: Path, key: str = "eval_reward", window: int = 10,
           protocol: str | None = None) -> Path | None:
    """Fig. 4: six panels (scenario x density), ``key`` against the training episode per
    method in one protocol (``fig4_protocol``, ``in_fig4``), mean and 95% band over seeds (each seed's
    curve smoothed over ``window`` evaluation points, then interpolated onto one grid)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if protocol is None:  # the report's tables pass theirs, so tables and figures agree
        protocol = fig4_protocol([r for r in runs if r["kind"] == "train"])
    train = [r for r in _with_curve(runs, key) if in_fig4(r["method"], protocol)]
    if not train:
        return None
    colour = _colours({r["method"] for r in train})
    rows = len(colour)
    fig, axes = plt.subplots(2, 3, figsize=(15, 8 + 0.22 * rows), sharex=False)
    handles: dict = {}
    for i, s in enumerate(SCENARIOS):
        for j, d in enumerate(DENSITIES):
            _panel(axes[i][j], _select(train, scenario=s, density=d), key, window, colour,
                   handles)
            axes[i][j].set_title(f"scenario {s}, {d}")
    if protocol:
        fig.suptitle(f"protocol: {protocol.replace(',', ', ')}", fontsize=10)
    # one legend for all panels, below them, one method a line (LDPD's settings are long)
    labels = [f"{m} (n={'/'.join(map(str, ns))})" for m, (_, ns) in handles.items()]
    fig.legend([h for h, _ in handles.values()], labels, loc="lower center", ncol=1,
               fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.22 * rows / (8 + 0.22 * rows) + 0.01, 1, 1))
    path = out / f"fig4_{_key_name(key)}.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def variant_curves(runs, out: Path, key: str = "eval_reward", window: int = 10) -> list[Path]:
    """Per cell with more than one method: every training run's curve there, one panel per
    protocol (``split_method``: the env, evaluation, schedule and budget the runs shared), the
    methods and their variants (teaching settings, baseline switches) inside it; one figure
    a cell (``curves_s{scenario}_{density}_{key}.png``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    train = _with_curve(runs, key)
    for s in SCENARIOS:
        for d in DENSITIES:
            sel = _select(train, scenario=s, density=d)
            if len({r["method"] for r in sel}) < 2:
                continue
            groups: dict[str, list[dict]] = {}
            for r in sel:
                own, proto = split_method(r["method"])
                groups.setdefault(proto, []).append({**r, "method": own})
            order = sorted(groups, key=lambda g: (g != "", g))  # today's protocol first
            cols = min(3, len(order))
            nrows = -(-len(order) // cols)
            colour = _colours({r["method"] for g in groups.values() for r in g})
            # each panel's legend in a strip of its own under it, long LDPD labels wrapped:
            # inside the panel, tight_layout shrank the axes to make room for it
            labels = {g: _legend_labels(groups[g]) for g in order}
            strip = [max(sum(t.count("\n") + 1 for t in labels[g])
                         for g in order[r * cols:(r + 1) * cols]) for r in range(nrows)]
            ratios = [h for r in range(nrows) for h in (4.0, 0.16 * strip[r] + 0.2)]
            fig = plt.figure(figsize=(6 * cols, sum(ratios) + 0.6))
            grid = fig.add_gridspec(2 * nrows, cols, height_ratios=ratios)
            for k, g in enumerate(order):
                r, c = divmod(k, cols)
                ax, below = fig.add_subplot(grid[2 * r, c]), fig.add_subplot(grid[2 * r + 1, c])
                handles: dict = {}
                _panel(ax, groups[g], key, window, colour, handles)
                ax.set_title("today's protocol" if not g else g.replace(",", ", "),
                             fontsize=9, wrap=True)
                below.axis("off")
                below.legend([h for h, _ in handles.values()], labels[g], loc="upper center",
                             fontsize=6.5, frameon=False).set_in_layout(False)
            fig.suptitle(f"scenario {s}, {d}: every training run, one panel per protocol")
            fig.tight_layout(rect=(0, 0, 1, 1 - 0.5 / fig.get_figheight()))  # the suptitle's
            path = out / f"curves_s{s}_{d}_{_key_name(key)}.png"
            fig.savefig(path, dpi=90)
            plt.close(fig)
            paths.append(path)
    return paths


def _last_window(curve, width: int = 4000) -> float:
    """Mean evaluation reward over the curve's last ``width`` episodes."""
    end = max(float(row["episode"]) for row in curve)
    return _window_mean(curve, max(end - width, 0), end)


def early_and_final(runs) -> tuple[list[str], list[dict]]:
    """Per method and cell: the mean evaluation reward over episodes 0-4 000 (the paper's
    early exploration) and over the last 4 000, the final 30-seed reward and, where the final
    checkpoints were scored on held-out seeds (``eval_heldout_N.json``), that reward: a
    30-seed final moves by up to ±13 against 300 seeds (results/heldout.md). Mean and 95%
    interval over seeds."""
    lines = ["| Scenario | Density | Method | mean eval reward, episodes 0-4 000 | last 4 000 "
             "episodes | final reward (30 seeds) | final, held-out seeds | final success | "
             "seeds |", "|---|---|---|---|---|---|---|---|---|"]
    rows = []
    train = [r for r in runs if r["kind"] == "train"]
    for s in SCENARIOS:
        for d in DENSITIES:
            for m in sorted({r["method"] for r in _select(train, scenario=s, density=d)}):
                rs = _select(train, scenario=s, density=d, method=m)
                curves_ = [r["curve"] for r in rs if r.get("curve")]  # a re-evaluation: none
                e = mean_ci([_window_mean(c, 0, 4000) for c in curves_])
                last = mean_ci([_last_window(c) for c in curves_])
                f = mean_ci([r["eval"]["reward"] for r in rs])
                held = [r["heldout"] for r in rs if r.get("heldout")]
                h = mean_ci([ev["reward"] for _, ev in held])
                held_text = (f"{_fmt(*h)}, {'/'.join(sorted({str(n) for n, _ in held}))} seeds"
                             if held else "")
                sc = mean_ci([r["eval"]["success_rate"] for r in rs])
                seeds = ",".join(str(r["seed"]) for r in sorted(rs, key=lambda r: r["seed"]))
                lines.append(f"| {s} | {d} | {m} | {_fmt(*e)} | {_fmt(*last)} | {_fmt(*f)} | "
                             f"{held_text} | {_fmt(*sc, pct=True)} | {seeds} |")
                rows.append({"scenario": s, "density": d, "method": m, "early_mean": e[0],
                             "early_ci95": e[1], "last4000_mean": last[0],
                             "last4000_ci95": last[1], "final_mean": f[0], "final_ci95": f[1],
                             "heldout_mean": h[0], "heldout_ci95": h[1], "heldout_n": h[2],
                             "success_mean": sc[0], "n": f[2], "seeds": seeds})
    return lines, rows


#: the windows of the ablation table, in training episodes: the paper's teaching phase, the
#: 2 000 after it, the paper's early exploration (0-4 000); the budget's last 1 000 is added
ABLATION_WINDOWS = ((0, 2000), (2000, 4000), (0, 4000))
_BUDGET = re.compile(r"^train\.episodes=(\d+)$")


def ablation_sets(runs) -> list[dict]:
    """Per cell and shorter budget N (a protocol that differs from today's only by
    ``train.episodes=N``): the runs at that budget (the ablation arms) and today's runs of the
    cell (the controls: the paper-budget runs, whose first N episodes are what a run of budget
    N trains: nothing in training reads the budget). Each run named by its own settings."""
    train = [r for r in runs if r["kind"] == "train" and r.get("curve")]
    out = []
    for s in SCENARIOS:
        for d in DENSITIES:
            sel = _select(train, scenario=s, density=d)
            split = [(r, *split_method(r["method"])) for r in sel]
            budgets = sorted({int(_BUDGET.match(p).group(1)) for _, _, p in split
                              if _BUDGET.match(p)})
            for n in budgets:
                arms = [{**r, "method": own} for r, own, p in split if p == f"train.episodes={n}"]
                # an arm carried on to the paper's budget (experiments/extend_sweep.sh) is the
                # arm again over these episodes: not a control of itself
                armed = {a["method"] for a in arms}
                ctrl = [{**r, "method": own, "curve": [row for row in r["curve"]
                                                       if float(row["episode"]) <= n]}
                        for r, own, p in split if p == "" and own not in armed]
                if arms and ctrl:
                    out.append({"scenario": s, "density": d, "budget": n,
                                **_factor_shared(arms, ctrl)})
    return out


def _factor_shared(arms: list[dict], ctrl: list[dict]) -> dict:
    """The arms and controls relabelled without the settings every variant of their method
    shares (``shared``: method -> those items), so that a label says what the arm changed:
    ``ldpd[teaching.lambda0=1.0]``, and ``ldpd (shared settings, defaults otherwise)`` for a
    run that sets nothing else. Each run keeps its full name in ``full``."""
    names = {r["method"] for r in arms + ctrl}
    shared: dict[str, list[str]] = {}
    for base in {m.split("[")[0] for m in names}:
        variants = [set(_items(m)) for m in names if m.split("[")[0] == base]
        common = set.intersection(*variants) if len(variants) > 1 else set()
        if common:  # in the order the first variant names them
            first = next(m for m in sorted(names) if m.split("[")[0] == base)
            shared[base] = [i for i in _items(first) if i in common]

    def relabel(r):
        base = r["method"].split("[")[0]
        if base not in shared:
            return {**r, "full": r["method"]}
        rest = [i for i in _items(r["method"]) if i not in shared[base]]
        label = (f"{base}[{','.join(rest)}]" if rest
                 else f"{base} (shared settings, defaults otherwise)")
        return {**r, "method": label, "full": r["method"]}

    return {"arms": [relabel(r) for r in arms], "controls": [relabel(r) for r in ctrl],
            "shared": shared}


def ablations(runs, out: Path, window: int = 10) -> tuple[list[str], list[dict]]:
    """Issue 13's ablations: per ``ablation_sets`` entry, a table of the mean evaluation
    reward (and success) per method over ``ABLATION_WINDOWS`` and the budget's last 1 000
    episodes, mean and 95% interval over seeds, arms next to the controls, and the curves of
    both on one panel up to the budget (``ablation_s{s}_{d}_{budget}_{reward,success}.png``)."""
    lines, rows = [], []
    for a in ablation_sets(runs):
        s, d, n = a["scenario"], a["density"], a["budget"]
        wins = [w for w in ABLATION_WINDOWS if w[1] <= n] + [(n - 1000, n)]
        budget = f"{n:,}".replace(",", " ")  # 5 000, as the notes write it
        lines += [f"### Scenario {s}, {d}: episodes 0-{budget}", "",
                  "| Method | runs | " + " | ".join(f"reward {lo}-{hi}" for lo, hi in wins)
                  + f" | success 0-{min(n, 4000)} | seeds |",
                  "|---|---|" + "---|" * (len(wins) + 2)]
        lines[-2:-2] = [f"Every `{base}` row also has `{','.join(items)}`." for base, items
                        in sorted(a["shared"].items())] + [""] * bool(a["shared"])
        for label, group in (("ablation", a["arms"]), ("control", a["controls"])):
            for m in sorted({r["method"] for r in group}):
                rs = sorted(_select(group, method=m), key=lambda r: r["seed"])
                cells = [mean_ci([_window_mean(r["curve"], lo, hi) for r in rs])
                         for lo, hi in wins]
                sc = mean_ci([_window_mean(r["curve"], 0, min(n, 4000), "success_rate")
                              for r in rs])
                seeds = ",".join(str(r["seed"]) for r in rs)
                lines.append(f"| {m} | {label} | " + " | ".join(_fmt(*c) for c in cells)
                             + f" | {_fmt(*sc, pct=True)} | {seeds} |")
                rows.append({"scenario": s, "density": d, "budget": n, "method": m,
                             "full_method": rs[0]["full"], "group": label, "seeds": seeds,
                             "success_mean": sc[0],
                             **{f"reward_{lo}_{hi}_mean": c[0] for (lo, hi), c in zip(wins, cells)},
                             **{f"reward_{lo}_{hi}_ci95": c[1] for (lo, hi), c in zip(wins, cells)}})
        lines.append("")
        for key in ("eval_reward", "success_rate"):
            p = _ablation_figure(a, out, key, window)
            if p is not None:
                lines += [f"![{p.stem}]({p.name})", ""]
    return lines, rows


def _ablation_figure(a: dict, out: Path, key: str, window: int) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [r for r in a["arms"] + a["controls"] if key in r["curve"][0]]
    if not runs:
        return None
    fig, ax = plt.subplots(figsize=(10, 6))
    handles: dict = {}
    _panel(ax, runs, key, window, _colours({r["method"] for r in runs}), handles)
    _legend(ax, handles)
    ax.set_title(f"scenario {a['scenario']}, {a['density']}: ablations over "
                 f"{a['budget']} episodes, next to the first {a['budget']} of today's runs",
                 fontsize=9)
    fig.tight_layout()
    path = out / f"ablation_s{a['scenario']}_{a['density']}_{a['budget']}_{_key_name(key)}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_csv(path: Path, rows: list[dict]) -> None:
    if not rows:
        path.write_text("")
        return
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def report(paths, out: Path) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = load_runs(paths)
    again = sum("final_from" in r for r in runs)
    parts = ["# Reproduction report", "",
             f"{len(runs) - again} run directories: "
             f"{sum(r['kind'] == 'train' and 'final_from' not in r for r in runs)} training "
             f"runs ({again} evaluations again, `{'` / `'.join(AGAIN)}` / `eval_again_*.json`: rows "
             "of their own), "
             f"{sum(r['kind'] == 'eval' for r in runs)} evaluations, "
             f"{sum(r['kind'] == 'duplicate' for r in runs)} repeats of a run (not counted). Each cell: this "
             "platform's mean ± the 95% interval over seeds (n = seeds), then / the paper's "
             "number. `missing`: no run for that cell.", ""]
    protocol = fig4_protocol([r for r in runs if r["kind"] == "train"])
    main = [r for r in runs if in_main(r, protocol)]
    scope = protocol or "today's env and evaluation"
    parts += [f"The tables and Fig. 4 hold the runs of one protocol ({scope}; LDPD with any of "
              "its teaching settings). Every other run (an earlier env, argmax evaluation, "
              "another schedule or budget, a baseline's switch) is in the same tables under "
              "*Every run* below, named by what it changed. The CSV files hold every run.", ""]
    tables = (("table1", "Table I: success rate", table1),
              ("table2", "Table II: evaluation reward, collision rate, average speed (m/s), "
                         "average PET (s). PET here is the post-encroachment time in seconds at "
                         "the merge conflict zone; the paper's values come from its lineage's "
                         "proxy (decision steps between two vehicles within 5 m), so that column "
                         "is not comparable", table2),
              ("table3", "Table III: teacher and students, success rate", table3),
              ("table4", "Tables IV-V: cross-density tests (LDPD)", table4),
              ("early", "Early exploration and final performance", early_and_final))
    every = {}
    for name, title, fn in tables:
        every[name] = fn(runs)
        write_csv(out / f"{name}.csv", every[name][1])
        parts += [f"## {title}", "", *fn(main)[0], ""]
    # Fig. 4's reward and success, then on the same panels two diagnostics: the evaluation
    # speed and the students' policy entropy (a collapse at the end of teaching shows there)
    for key in ("eval_reward", "success_rate", "avg_speed", "entropy"):
        p = curves(runs, out, key, protocol=protocol)
        if p is not None:
            parts += [f"![{key}]({p.name})", ""]
    variants = [p for key in ("eval_reward", "success_rate") for p in variant_curves(runs, out, key)]
    if variants:
        parts += ["## Every run of a cell: the variants and ablations", "",
                  f"Fig. 4 above shows each method in one protocol ({scope}; LDPD with any "
                  "of its teaching settings). Here every training run of a cell is drawn: one panel per "
                  "protocol (the env, evaluation, schedule and budget its runs shared, as Table II "
                  "names them), its methods and their variants inside.", ""]
        parts += [f"![{p.stem}]({p.name})\n" for p in sorted(variants)]
    abl_lines, abl_rows = ablations(runs, out)
    write_csv(out / "ablations.csv", abl_rows)
    if abl_lines:
        parts += ["## Ablations: runs of a shorter budget next to today's", "",
                  "Runs whose protocol is today's but for a shorter budget (`train.episodes`), "
                  "next to the same cell's runs in today's protocol over the same episodes "
                  "(nothing in training reads the budget, so a paper-budget run's first "
                  "episodes are what the shorter run trains). Each cell: the mean evaluation "
                  "reward over the window's evaluation points (3 episodes each), mean ± 95% "
                  "interval over seeds.", "", *abl_lines]
    parts += ["## Every run: all protocols and variants", ""]
    for name, title, _ in tables:
        parts += [f"### {title.split(':')[0]}: every run", "", *every[name][0], ""]
    parts += ["## Runs", "", "| directory | method | scenario | density | seed |",
              "|---|---|---|---|---|"]
    for r in sorted(runs, key=lambda r: (r["kind"], r["method"], r["scenario"], r["density"],
                                         str(r["seed"]))):
        note = f" (repeats {r['duplicate_of']}: not counted)" if r["kind"] == "duplicate" else ""
        note += f" ({r['final_from']})" if "final_from" in r else ""
        parts.append(f"| {r['dir']}{note} | {r['method']} | {r['scenario']} | {r['density']} | "
                     f"{r['seed']} |")
    path = out / "REPORT.md"
    path.write_text("\n".join(parts) + "\n")
    return path


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m ldpd.report", description=__doc__.split("\n")[0])
    p.add_argument("paths", nargs="+", help="run directories, or folders holding them")
    p.add_argument("--out", default="results/report")
    args = p.parse_args(argv)
    try:
        path = report(args.paths, Path(args.out))
    except (FileNotFoundError, ValueError) as e:
        print(f"ldpd.report: error: {e}", file=sys.stderr)
        sys.exit(2)
    print(f"written {path}")


if __name__ == "__main__":
    main()

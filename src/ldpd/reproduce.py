"""The paper from one command: what its tables need is run (what is missing only), then the report.

    python -m ldpd.reproduce [tables=1,2,3,4,5] [budget=paper|quarter|smoke] [out=DIR]
                             [scenarios=1,2] [densities=easy,medium,hard] [seeds=0,2000,2021]
                             [methods=maa2c,mappo,maacktr,ldpd] [num_envs=8] [parallel=1]
                             [llm_models=openai/gpt-4o-mini,...] [dry_run=false]
                             [ldpd_overrides="teaching.execute=student ..."]

What each table needs (``plan``):

* Tables II, III and Fig. 4: the training runs, methods x scenarios x densities x seeds, as one
  Hydra multirun on the population launcher (``python -m ldpd.run -m ... hydra/launcher=population
  hydra.sweep.dir=OUT/train``): the 12 runs of a (scenario, density) cell train side by side in
  one process, ``parallel`` cells at a time (one core each);
* Table I: ``ldpd.evaluate`` with ``driver=expert`` and ``driver=dilu`` per cell, with
  ``driver=llm teacher.model=M`` for each of ``llm_models`` (a user with an API key fills the
  GPT-3.5 / GPT-4o rows), and the LDPD students of the training runs;
* Tables IV-V: ``ldpd.evaluate checkpoint=...`` of each LDPD run trained on hard (applied to easy
  and medium) and on medium (applied to easy).

``ldpd_overrides`` (Hydra overrides, space separated) trains the LDPD runs with these settings
instead of the defaults, in a sweep of their own (``OUT/train_ldpd``); its ``teacher.*`` keys
also make a Table III row of that teacher (``driver=expert`` with them). The LDPD rows of
``results/`` were made with
``ldpd_overrides="teaching.execute=student teaching.extra_steps=kl teacher.expert.cruise_speed=30
teacher.expert.time_gap=0.6"``.

A step whose output exists is skipped; a training run cut short resumes (the launcher sees its
checkpoint). Each step is one subprocess; its command is printed first and logged to
``OUT/commands.txt``. The report (``ldpd.report``) is written to ``OUT/REPORT.md`` at the end,
with missing cells marked. ``budget``: ``paper`` (20 000 episodes, 2 000 taught), ``quarter``
(5 000 / 500), ``smoke`` (a few episodes and 2 evaluation seeds: minutes, what the test runs).
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

from ldpd.report import DENSITIES, METHODS, report

BUDGETS = {
    "paper": ["experiment=paper"],
    "quarter": ["experiment=paper", "train.episodes=5000", "teaching.episodes=500"],
    "smoke": ["experiment=smoke"],
}
EVAL_SEEDS = {"smoke": ["eval.seeds=[0,20]"]}  # drivers and cross-density tests
TABLES = (1, 2, 3, 4, 5)
DEFAULTS = {"tables": "1,2,3,4,5", "budget": "paper", "out": "results/reproduce",
            "scenarios": "1,2", "densities": ",".join(DENSITIES), "seeds": "0,2000,2021",
            "methods": ",".join(METHODS), "num_envs": "8", "llm_models": "", "parallel": "1",
            "dry_run": "false", "ldpd_overrides": ""}
CROSS = (("hard", "easy"), ("hard", "medium"), ("medium", "easy"))


class ReproduceError(ValueError):
    pass


def parse(argv: list[str]) -> dict:
    opts = dict(DEFAULTS)
    for a in argv:
        key, sep, value = a.partition("=")
        if not sep or key not in DEFAULTS:
            raise ReproduceError(f"{a!r}: expected KEY=VALUE with KEY one of "
                                 f"{', '.join(DEFAULTS)}")
        opts[key] = value
    if opts["budget"] not in BUDGETS:
        raise ReproduceError(f"budget={opts['budget']!r}: allowed values are "
                             f"{', '.join(BUDGETS)}")
    lists = {k: [x for x in opts[k].split(",") if x] for k in
             ("tables", "scenarios", "densities", "seeds", "methods", "llm_models")}
    try:
        tables = [int(t) for t in lists["tables"]]
        scenarios = [int(s) for s in lists["scenarios"]]
        seeds = [int(s) for s in lists["seeds"]]
        num_envs = int(opts["num_envs"])
        parallel = int(opts["parallel"])
    except ValueError as e:
        raise ReproduceError(f"a number was expected: {e}") from None
    for name, got, allowed in (("tables", tables, TABLES), ("scenarios", scenarios, (1, 2)),
                               ("densities", lists["densities"], DENSITIES),
                               ("methods", lists["methods"], METHODS)):
        bad = [x for x in got if x not in allowed]
        if bad:
            raise ReproduceError(f"{name}={','.join(map(str, bad))}: allowed values are "
                                 f"{', '.join(map(str, allowed))}")
    ldpd = _ldpd_overrides(opts["ldpd_overrides"], opts["budget"])
    if ldpd and "ldpd" not in lists["methods"] and not {4, 5} & set(tables):
        raise ReproduceError(f"ldpd_overrides={opts['ldpd_overrides']!r}: no LDPD run to apply "
                             f"them to (methods={opts['methods']}, tables={opts['tables']})")
    return {"tables": tables, "budget": opts["budget"], "out": Path(opts["out"]),
            "scenarios": scenarios, "densities": lists["densities"], "seeds": seeds,
            "methods": lists["methods"], "num_envs": num_envs, "parallel": parallel,
            "llm_models": lists["llm_models"], "ldpd_overrides": ldpd,
            "dry_run": opts["dry_run"].lower() in ("1", "true", "yes")}


def _ldpd_overrides(text: str, budget: str) -> list[str]:
    """The LDPD runs' own overrides, checked now (composed as ``ldpd.run`` would) rather than
    an hour into the sweep."""
    try:
        overrides = shlex.split(text)
    except ValueError as e:
        raise ReproduceError(f"ldpd_overrides={text!r}: {e}") from None
    for o in overrides:
        key, sep, _ = o.partition("=")
        if not sep or not key or key.lstrip("+~").startswith("hydra"):
            raise ReproduceError(f"ldpd_overrides: {o!r} is not a KEY=VALUE override of the "
                                 "run's config (hydra.* keys are the sweep's)")
    if overrides:
        from ldpd.config import compose_config
        try:
            compose_config([*BUDGETS[budget], "algo=ldpd", *overrides])
        except Exception as e:  # Hydra's and ldpd's config errors: all name the key
            why = f"{e}" + (f": {e.__cause__}" if e.__cause__ else "")  # Hydra's detail
            raise ReproduceError(f"ldpd_overrides={text!r}: {why}") from None
    return overrides


def _py(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


def plan(o: dict) -> list[tuple[str, list[str], Path]]:
    """(what, command, the file whose existence means done) for every step, in order."""
    out, budget = o["out"], BUDGETS[o["budget"]]
    ev_seeds = EVAL_SEEDS.get(o["budget"], [])
    steps = []
    tables = set(o["tables"])
    methods = list(o["methods"])
    if tables & {4, 5} and "ldpd" not in methods:
        methods.append("ldpd")  # the cross-density tests are of LDPD runs
    cells = [(s, d) for s in o["scenarios"] for d in o["densities"]]
    if tables & {4, 5}:  # the trained densities the cross tests need
        cells += [(s, d) for s in o["scenarios"] for d in ("hard", "medium")
                  if (s, d) not in cells]
    if tables:  # every table needs the training runs; one sweep, one population per cell
        scen = sorted({s for s, _ in cells})
        dens = [d for d in DENSITIES if d in {d for _, d in cells}]
        own = o["ldpd_overrides"]
        # LDPD with its own settings cannot share a Hydra sweep (a cartesian product)
        sweeps = [(train_dirs(o)[0], [m for m in methods if not (own and m == "ldpd")], [])]
        if own and "ldpd" in methods:
            sweeps.append((train_dirs(o)[1], ["ldpd"], own))
        for sweep, algos, extra in sweeps:
            if not algos:
                continue
            steps.append((f"train {len(scen) * len(dens)} cells: {','.join(algos)}", _py(
                "ldpd.run", "-m", *budget, f"scenario={','.join(map(str, scen))}",
                f"density={','.join(dens)}", f"algo={','.join(algos)}",
                f"seed={','.join(map(str, o['seeds']))}", f"env.num_envs={o['num_envs']}",
                *extra, "train.progress=log", "hydra/launcher=population",
                f"hydra.launcher.processes={o['parallel']}", f"hydra.sweep.dir={sweep}"),
                sweep / ".done"))
    if tables & {1, 3}:
        for s, d in [(s, d) for s in o["scenarios"] for d in o["densities"]]:
            drivers = [("expert", []), ("dilu", [])] if 1 in tables else [("expert", [])]
            taught = [x for x in o["ldpd_overrides"] if x.startswith("teacher.")]
            drivers += [("expert_taught", taught)] if taught else []  # Table III's teacher
            drivers += [(f"llm_{m.replace('/', '_')}", [f"teacher.model={m}"])
                        for m in o["llm_models"]] if 1 in tables else []
            for name, extra in drivers:
                run = out / "drivers" / f"{name}_s{s}_{d}"
                driver = name.split("_")[0]
                steps.append((f"driver {name} scenario {s} {d}", _py(
                    "ldpd.evaluate", f"driver={driver}", *extra, f"scenario={s}",
                    f"density={d}", *ev_seeds, f"hydra.run.dir={run}"), run / "eval.json"))
    return steps


def train_dirs(o: dict) -> tuple[Path, Path]:
    """The sweep of the default runs, and that of LDPD with ``ldpd_overrides``."""
    return o["out"] / "train", o["out"] / "train_ldpd"


def cross_steps(o: dict) -> list[tuple[str, list[str], Path]]:
    """Tables IV-V: made after training (they need its checkpoints)."""
    if not set(o["tables"]) & {4, 5}:
        return []
    steps = []
    ev_seeds = EVAL_SEEDS.get(o["budget"], [])
    for s in o["scenarios"]:
        for trained, applied in CROSS:
            runs = [(sweep, r) for sweep in train_dirs(o)
                    for r in sorted(sweep.glob(f"*_ldpd_s{s}_{trained}_seed*"))]
            for sweep, run in runs:
                if not (run / "checkpoints" / "last.pt").exists():
                    continue
                # the two sweeps number their jobs alike: keep their tests apart
                name = run.name if sweep == train_dirs(o)[0] else f"{sweep.name}_{run.name}"
                dst = o["out"] / "cross" / f"s{s}_{trained}_to_{applied}" / name
                steps.append((f"cross {run.name} on {applied}", _py(
                    "ldpd.evaluate", f"checkpoint={run}", f"density={applied}", *ev_seeds,
                    "record.enabled=false", f"hydra.run.dir={dst}"), dst / "eval.json"))
    return steps


def execute(steps, out: Path, dry_run: bool) -> list[str]:
    """Runs the steps that are not done; returns the failures (one line each)."""
    failed = []
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "LITELLM_LOCAL_MODEL_COST_MAP": "True"}
    for what, cmd, done in steps:
        line = shlex.join(cmd[1:] if cmd[0] == sys.executable else cmd)
        if done.exists():
            print(f"done before: {what}")
            continue
        print(f"run: {what}: python {line}", flush=True)
        if dry_run:
            continue
        with (out / "commands.txt").open("a") as f:
            f.write(f"python {line}\n")
        t0 = time.perf_counter()
        r = subprocess.run(cmd, env=env)
        if r.returncode != 0:
            failed.append(f"{what}: exit {r.returncode} (python {line})")
            continue
        if done.name == ".done":
            done.write_text(f"{time.perf_counter() - t0:.0f} s\n")
    return failed


def main(argv=None) -> None:
    try:
        o = parse(list(sys.argv[1:] if argv is None else argv))
    except ReproduceError as e:
        print(f"ldpd.reproduce: error: {e}", file=sys.stderr)
        sys.exit(2)
    failed = execute(plan(o), o["out"], o["dry_run"])
    failed += execute(cross_steps(o), o["out"], o["dry_run"])
    if not o["dry_run"]:
        path = report([o["out"]], o["out"])
        print(f"written {path}")
    for f in failed:
        print(f"ldpd.reproduce: failed: {f}", file=sys.stderr)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()

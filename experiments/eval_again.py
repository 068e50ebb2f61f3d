"""Each run's final checkpoint evaluated again on the 30 final seeds, beside its eval.json, as a
row of its own in ldpd.report.

- Without ``--set`` (evaluation noise, issue 13): with the other action choice, sampled actions
  (``eval.deterministic=false``, the lineage's evaluation and today's default) for a run whose
  eval.json took argmax ones, argmax for a sampled one: writes eval_sampled.json or
  eval_argmax.json and prints argmax next to sampled.
- ``--set KEY=VALUE`` (one ldpd.evaluate override, e.g. ``env.remove_exited=false``: the lineage's
  episode, whose CAVs drive on past the road's end): today's defaults (sampled actions) with that
  setting: writes eval_again_<key>_<value>.json and prints the run's sampled evaluation (its
  eval.json or eval_sampled.json, made first where missing) next to these.
- ``--held-out N`` (how much of a final figure is its 30 seeds' luck): the same evaluation as
  eval.json on N other seeds (200 000, 200 020, ..., used by no training, interval or final
  evaluation, nor by ldpd.imitation's teacher episodes): writes eval_heldout_N.json and prints
  it next to the run's eval.json.

Usage: python3 experiments/eval_again.py [--set KEY=VALUE | --held-out N] RUN_DIR...  (from the repository
root; reruns skip the runs that have been evaluated again)"""
import argparse
import json
import os
import re
import statistics as st
import subprocess
import tempfile
from pathlib import Path

import yaml

ENV = {**os.environ, "LITELLM_LOCAL_MODEL_COST_MAP": "True", "MPLBACKEND": "Agg",
       "SDL_AUDIODRIVER": "dummy", "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}


HELD_OUT = 200_000  # the first held-out seed (--held-out): above every other evaluation's


def argmax_run(run: Path) -> bool:
    """Whether the run's own final evaluation took argmax actions (its config says)."""
    for p in (run / ".hydra" / "config.yaml", run / "config.yaml"):
        if p.exists():
            return bool(((yaml.safe_load(p.read_text()) or {}).get("eval") or {})
                        .get("deterministic", True))
    raise FileNotFoundError(f"{run}: no .hydra/config.yaml (not a run directory)")


def own_env(run: Path) -> list[str]:
    """The run's own ``env.overrides.*`` command-line items (its traffic counts, say), which
    ldpd.evaluate does not take from a checkpoint by itself (only the observation's): without
    them an evaluation again would score the run in another env than its eval.json."""
    for p in (run / ".hydra" / "overrides.yaml", run / "overrides.yaml"):
        if p.exists():
            items = yaml.safe_load(p.read_text()) or []
            return [str(o) for o in items if str(o).lstrip("+~").startswith("env.overrides.")]
    return []


def _key(item: str) -> str:
    return item.split("=", 1)[0].lstrip("+~")


def again(run: Path, out: Path, overrides: list[str]) -> dict:
    """ldpd.evaluate of the run's checkpoint in its own env with ``overrides`` (which win over
    the run's own items of the same key: Hydra refuses a key given twice), kept in ``out``."""
    if not out.exists():
        given = {_key(o) for o in overrides}
        own = [o for o in own_env(run) if _key(o) not in given]
        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run([".venv/bin/python", "-m", "ldpd.evaluate", f"checkpoint={run}",
                            *own, *overrides, "record.enabled=false",
                            f"hydra.run.dir={tmp}"],
                           check=True, env=ENV, stdout=subprocess.DEVNULL)
            out.write_text((Path(tmp) / "eval.json").read_text())
    return json.loads(out.read_text())


def _cells(vals: list[float], fmt: str = "{:.1f}") -> str:
    return f"{fmt.format(st.mean(vals))} ({' / '.join(fmt.format(v) for v in vals)})"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", dest="setting", metavar="KEY=VALUE",
                    help="one ldpd.evaluate override, e.g. env.remove_exited=false")
    ap.add_argument("--held-out", type=int, metavar="N",
                    help="the run's own evaluation on N seeds no other evaluation uses")
    ap.add_argument("runs", nargs="+", type=Path)
    a = ap.parse_args(argv)
    if a.held_out is not None and (a.held_out < 1 or a.setting is not None):
        ap.error(f"--held-out {a.held_out}: a positive number of seeds, without --set")
    if a.setting is not None and not re.fullmatch(r"[A-Za-z_][\w.]*=[\w.\-]+", a.setting):
        ap.error(f"--set {a.setting!r}: expected KEY=VALUE, e.g. env.remove_exited=false")
    groups: dict[str, list] = {}
    for r in a.runs:
        name = r.name.rsplit("_seed", 1)[0]
        own = json.loads((r / "eval.json").read_text())
        was_argmax = argmax_run(r)
        if a.held_out is not None:
            seeds = ",".join(str(HELD_OUT + 20 * k) for k in range(a.held_out))
            groups.setdefault(name, []).append(
                (own, again(r, r / f"eval_heldout_{a.held_out}.json", [f"eval.seeds=[{seeds}]"])))
            continue
        if a.setting is not None:
            key, value = a.setting.split("=", 1)
            out = r / f"eval_again_{key.split('.')[-1]}_{value.lower()}.json"
            sampled = again(r, r / "eval_sampled.json", ["eval.deterministic=false"]) \
                if was_argmax else own
            groups.setdefault(name, []).append((sampled, again(r, out, [a.setting])))
            continue
        flip = not was_argmax
        other = again(r, r / ("eval_argmax.json" if flip else "eval_sampled.json"),
                      [f"eval.deterministic={str(flip).lower()}"])
        groups.setdefault(name, []).append((own, other) if was_argmax else (other, own))
    left, right = ("sampled", a.setting) if a.setting else ("argmax", "sampled")
    if a.held_out is not None:
        left, right = "the 30 final seeds", f"{a.held_out} held-out seeds"
    print(f"| runs | {left}: reward, per seed | {right}: reward, per seed | "
          f"success ({left} / {right}) | m/s ({left} / {right}) |")
    print("|---|---|---|---|---|")
    for name, pairs in groups.items():
        a_, b_ = [p[0] for p in pairs], [p[1] for p in pairs]
        print(f"| {name} | {_cells([e['reward'] for e in a_])} | {_cells([e['reward'] for e in b_])} | "
              f"{100 * st.mean(e['success_rate'] for e in a_):.0f}% / "
              f"{100 * st.mean(e['success_rate'] for e in b_):.0f}% | "
              f"{st.mean(e['avg_speed'] for e in a_):.1f} / {st.mean(e['avg_speed'] for e in b_):.1f} |")


if __name__ == "__main__":
    main()

"""Evaluation noise (issue 13): each run's final checkpoint evaluated again on the 30 final seeds
with the other action choice: sampled actions (`eval.deterministic=false`, the lineage's
evaluation and today's default) for a run whose eval.json took argmax ones, argmax for a
sampled one. Writes eval_sampled.json or eval_argmax.json beside the run's eval.json (ldpd.report
reads either as a row of its own) and prints a Markdown table, argmax next to sampled.
Usage: python3 experiments/eval_again.py RUN_DIR...  (from the repository root; reruns skip
the runs that have been evaluated again)"""
import json
import os
import statistics as st
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

ENV = {**os.environ, "LITELLM_LOCAL_MODEL_COST_MAP": "True", "MPLBACKEND": "Agg",
       "SDL_AUDIODRIVER": "dummy", "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}


def argmax_run(run: Path) -> bool:
    """Whether the run's own final evaluation took argmax actions (its config says)."""
    for p in (run / ".hydra" / "config.yaml", run / "config.yaml"):
        if p.exists():
            return bool(((yaml.safe_load(p.read_text()) or {}).get("eval") or {})
                        .get("deterministic", True))
    raise FileNotFoundError(f"{run}: no .hydra/config.yaml (not a run directory)")


def again(run: Path, deterministic: bool) -> dict:
    out = run / ("eval_argmax.json" if deterministic else "eval_sampled.json")
    if not out.exists():
        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run([".venv/bin/python", "-m", "ldpd.evaluate", f"checkpoint={run}",
                            f"eval.deterministic={str(deterministic).lower()}",
                            "record.enabled=false", f"hydra.run.dir={tmp}"], check=True, env=ENV,
                           stdout=subprocess.DEVNULL)
            out.write_text((Path(tmp) / "eval.json").read_text())
    return json.loads(out.read_text())


def main(runs: list[str]) -> None:
    groups: dict[str, list] = {}
    for r in map(Path, runs):
        name = r.name.rsplit("_seed", 1)[0]
        own = json.loads((r / "eval.json").read_text())
        was_argmax = argmax_run(r)
        other = again(r, not was_argmax)
        groups.setdefault(name, []).append((own, other) if was_argmax else (other, own))
    print("| runs | argmax reward, per seed | sampled reward, per seed | "
          "argmax / sampled success |")
    print("|---|---|---|---|")
    for name, pairs in groups.items():
        a = [p[0]["reward"] for p in pairs]
        s = [p[1]["reward"] for p in pairs]
        sa = st.mean(p[0]["success_rate"] for p in pairs)
        ss = st.mean(p[1]["success_rate"] for p in pairs)
        print(f"| {name} | {st.mean(a):.1f} ({' / '.join(f'{v:.1f}' for v in a)}) | "
              f"{st.mean(s):.1f} ({' / '.join(f'{v:.1f}' for v in s)}) | "
              f"{100 * sa:.0f}% / {100 * ss:.0f}% |")


if __name__ == "__main__":
    main(sys.argv[1:])

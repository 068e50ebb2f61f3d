"""Evaluation noise (issue 13): each committed run's final checkpoint evaluated again on the 30
final seeds with sampled actions (the lineage's evaluation, `eval.deterministic=false`) next to
its eval.json (argmax actions, this platform's default). Writes eval_sampled.json beside each
eval.json and prints a Markdown table.
Usage: python3 experiments/eval_sampled.py RUN_DIR...  (from the repository root; reruns skip
the runs that have an eval_sampled.json)"""
import json
import os
import statistics as st
import subprocess
import sys
import tempfile
from pathlib import Path

ENV = {**os.environ, "LITELLM_LOCAL_MODEL_COST_MAP": "True", "MPLBACKEND": "Agg",
       "SDL_AUDIODRIVER": "dummy", "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}


def sampled(run: Path) -> dict:
    out = run / "eval_sampled.json"
    if not out.exists():
        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run([".venv/bin/python", "-m", "ldpd.evaluate", f"checkpoint={run}",
                            "eval.deterministic=false", "record.enabled=false",
                            f"hydra.run.dir={tmp}"], check=True, env=ENV,
                           stdout=subprocess.DEVNULL)
            out.write_text((Path(tmp) / "eval.json").read_text())
    return json.loads(out.read_text())


def main(runs: list[str]) -> None:
    groups: dict[str, list] = {}
    for r in map(Path, runs):
        name = r.name.rsplit("_seed", 1)[0]
        argmax = json.loads((r / "eval.json").read_text())
        groups.setdefault(name, []).append((argmax, sampled(r)))
    print("| runs | argmax (eval.json) reward, per seed | sampled reward, per seed | "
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

"""Table of experiments/query_settings.sh's runs: requests per taught episode and the
demo-budget outcome of each teacher.query setting (issue 11 item 4).

    .venv/bin/python experiments/query_settings_table.py [outputs/query_settings]
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

from omegaconf import OmegaConf


def row(run: Path) -> dict:
    metrics = list(csv.DictReader((run / "metrics.csv").open()))
    ev = json.loads((run / "eval.json").read_text())
    taught = [r for r in metrics if r.get("teacher/decisions") not in (None, "")]
    last = taught[-1] if taught else {}
    # a run directory has .hydra/config.yaml; its copy under results/ (collect.sh) config.yaml
    cfg_file = next((p for p in (run / ".hydra" / "config.yaml", run / "config.yaml")
                     if p.exists()), None)
    if cfg_file is None:
        sys.exit(f"{run}: no .hydra/config.yaml or config.yaml (not a run directory)")
    episodes = int(OmegaConf.load(cfg_file).teaching.episodes)

    def f(k: str) -> float:
        v = last.get(k, "")
        return float(v) if v not in ("", None) else 0.0

    return {"run": run.name, "requests": f("teacher/requests"), "expert_answers": f("teacher/expert_answers"),
            "cav_decisions": f("teacher/cav_decisions"), "teacher_s": f("teacher/decide_s"),
            "episodes": episodes, "wall_s": float(metrics[-1]["wall_s"]), "reward": ev["reward"],
            "success": ev["success_rate"], "collision": ev["collision_rate"], "speed": ev["avg_speed"]}


def main(root: str = "outputs/query_settings") -> None:
    if not Path(root).is_dir():
        sys.exit(f"{root}: not a directory (give the sweep of experiments/query_settings.sh)")
    runs = sorted(p for p in Path(root).iterdir()
                  if (p / "eval.json").exists() and (p / "metrics.csv").exists())
    if not runs:
        sys.exit(f"{root}: no finished run (a directory with eval.json and metrics.csv)")
    print("| run | requests / taught episode | CAV decisions answered by the expert without a request | "
          "teacher s / taught episode | training wall (s) | final reward | success | collision | m/s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for p in runs:
        r = row(p)
        n = r["episodes"]
        share = r["expert_answers"] / r["cav_decisions"] if r["cav_decisions"] else 0.0
        print(f"| {r['run']} | {r['requests'] / n:.1f} | {share:.0%} | {r['teacher_s'] / n:.3f} | "
              f"{r['wall_s']:.0f} | {r['reward']:.2f} | {r['success']:.0%} | {r['collision']:.2f} | {r['speed']:.2f} |")


if __name__ == "__main__":
    main(*sys.argv[1:])

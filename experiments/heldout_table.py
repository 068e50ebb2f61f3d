"""results/heldout.md: each group's final figure on the 30 final seeds (eval.json) next to the
same evaluation of the same checkpoints on 300 held-out seeds (eval_heldout_300.json, made by
``experiments/eval_again.py --held-out 300``), mean and 95% interval over the training seeds.

Usage: .venv/bin/python experiments/heldout_table.py [N]  (from the repository root)"""
import json
import sys
from pathlib import Path

from ldpd.report import mean_ci

N = int(sys.argv[1]) if len(sys.argv) > 1 else 300
CELLS = ("s1_easy", "s1_hard", "s1_medium", "s2_easy", "s2_medium", "s2_hard")


def fmt(values) -> str:
    m, ci, _ = mean_ci(values)
    return f"{m:.1f} ± {ci:.1f}"


lines = [f"# Final checkpoints on {N} held-out seeds", "",
         "How much of a final figure is its 30 seeds' draw: each run's final checkpoint scored "
         f"again, as in its eval.json (sampled actions), on {N} seeds no training, interval or final "
         "evaluation uses (200 000, 200 020, ...). Mean ± 95% interval over the 3 training seeds "
         "(0, 2000, 2021; a `_more` group's: 1000, 3000, 4000); success and speed: means.", "",
         "```", f"python3 experiments/eval_again.py --held-out {N} results/paper_<cell>/<group>_seed{{0,2000,2021}}_population",
         f".venv/bin/python experiments/heldout_table.py {N}", "```", "",
         "| cell | runs | reward, 30 final seeds | reward, held-out | success (final / held-out) | m/s (final / held-out) |",
         "|---|---|---|---|---|---|"]
for cell in CELLS:
    groups: dict[str, list] = {}
    for f in sorted(Path(f"results/paper_{cell}").glob(f"*_seed*_population/eval_heldout_{N}.json")):
        groups.setdefault(f.parent.name.rsplit("_seed", 1)[0], []).append(
            (json.loads((f.parent / "eval.json").read_text()), json.loads(f.read_text())))
    for name, pairs in groups.items():
        own, held = [p[0] for p in pairs], [p[1] for p in pairs]
        lines.append(
            f"| {cell.replace('_', ' ')} | {name} ({len(pairs)}) | {fmt([e['reward'] for e in own])} | "
            f"{fmt([e['reward'] for e in held])} | "
            f"{100 * sum(e['success_rate'] for e in own) / len(own):.0f}% / "
            f"{100 * sum(e['success_rate'] for e in held) / len(held):.0f}% | "
            f"{sum(e['avg_speed'] for e in own) / len(own):.1f} / "
            f"{sum(e['avg_speed'] for e in held) / len(held):.1f} |")
Path("results/heldout.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))

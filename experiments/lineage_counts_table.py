"""results/lineage_counts.md: each Table II group's final checkpoints on the 30 final seeds
with the paper's traffic counts (their eval.json) next to the same checkpoints with MARL_CAVs'
counts (results/lineage_counts/, made by ``experiments/lineage_counts.sh``), and the paper's
row; mean and 95% interval over the training seeds. Then the groups trained in MARL_CAVs'
counts (``results/paper_<cell>/*_lineage_counts_seed*_population``, ``env.traffic=lineage``):
early and late curve means, the final and 300 held-out seeds, next to the teacher on the same
seeds (``results/lineage_counts/<cell>/expert_fast*``) and the paper's rows; where three more
training seeds were trained, the six together; where each group's curves fall at the end
(its best 2 000-episode window against its last); and the checks that change one thing against
a more-seeds group (``<algo>_recheck_<what>_seed*``: a setting, or the code). Last,
``results/lineage/REPORT.md``: ``ldpd.report`` of those runs alone, with their cross-density
evaluations and the teacher in the same counts, so the paper's tables and Fig. 4 in that
protocol; and ``results/lineage/more_seeds/REPORT.md``, the same for the cells where three more
training seeds were trained (``*_lineage_counts_more_seed*``), six seeds a method.

Usage: .venv/bin/python experiments/lineage_counts_table.py  (from the repository root)"""
import csv
import json
from pathlib import Path

from ldpd.report import PAPER_T1, PAPER_T2, _last_window, _window_mean, mean_ci, report

CELLS = ("s1_easy", "s1_medium", "s1_hard", "s2_easy", "s2_medium", "s2_hard")
COUNTS = {"easy": "1-3 CAVs + 1-3 HVs", "medium": "2-4 + 2-4", "hard": "4-6 + 3-5"}
PAPER_COUNTS = {"easy": "2-4 + 2-4", "medium": "4-6 + 4-6", "hard": "6-8 + 6-8"}


def fmt(values) -> str:
    m, ci, n = mean_ci(values)
    return f"{m:.1f} ± {ci:.1f}" if n > 1 else f"{m:.1f}"


def read_runs(runs) -> tuple[list, list, list]:
    """Each run's eval.json, metrics.csv rows and 300-seed held-out eval (those that have one)."""
    evals = [json.loads((r / "eval.json").read_text()) for r in runs]
    curves = [list(csv.DictReader((r / "metrics.csv").open())) for r in runs]
    helds = [json.loads((r / "eval_heldout_300.json").read_text()) for r in runs
             if (r / "eval_heldout_300.json").exists()]
    return evals, curves, helds


def groups_of(cell: str, pattern: str, cut: str) -> dict[str, list]:
    """The cell's run directories matching ``pattern``, grouped by the name before ``cut``."""
    groups: dict[str, list] = {}
    for run in sorted(Path(f"results/paper_{cell}").glob(pattern)):
        groups.setdefault(run.name.rsplit(cut, 1)[0], []).append(run)
    return groups


def pct(evals, key="success_rate") -> str:
    return f"{100 * sum(e[key] for e in evals) / len(evals):.0f}%"


lines = ["# Final checkpoints with the lineage's traffic counts", "",
         "The paper says its densities \"generate between 2-4, 4-6, and 6-8 CAVs and HVs\"; "
         "this platform reads that as 2-4 CAVs and 2-4 HVs (easy), 4-6 and 4-6, 6-8 and 6-8. "
         "MARL_CAVs, the lineage the paper's baselines come from (`merge_env_v1.py`), draws 1-3 CAVs "
         "and 1-3 HVs (easy), 2-4 and 2-4 (medium), 4-6 and 3-5 (hard). Here each group's final "
         "checkpoints, trained with the paper's reading, are scored again with the lineage's "
         "counts on the same 30 final seeds (sampled actions, as eval.json). Mean ± 95% interval "
         "over the training seeds 0, 2000, 2021; success, collision and speed: means; the paper's "
         "Table II row in the last column.", "",
         "```", "experiments/lineage_counts.sh", ".venv/bin/python experiments/lineage_counts_table.py", "```", "",
         "| cell | runs | reward, the paper's counts (eval.json) | reward, the lineage's counts | "
         "success | collision | m/s | the paper's row (reward / collision / m/s) |",
         "|---|---|---|---|---|---|---|---|"]
for cell in CELLS:
    s, d = int(cell[1]), cell.split("_", 1)[1]
    base = Path("results/lineage_counts") / cell
    if not base.is_dir():
        continue
    teacher = base / "expert_fast" / "eval.json"
    if teacher.exists():
        t = json.loads(teacher.read_text())
        lines.append(f"| {cell.replace('_', ' ')} | the teacher (`driver=expert`, fast) | | "
                     f"{t['reward']:.1f} | {100 * t['success_rate']:.0f}% | "
                     f"{t['collision_rate']:.2f} | {t['avg_speed']:.1f} | |")
    groups: dict[str, list] = {}
    for f in sorted(base.glob("*_seed*/eval.json")):
        g = f.parent.name.rsplit("_seed", 1)[0]
        own = Path(f"results/paper_{cell}/{f.parent.name}_population/eval.json")
        groups.setdefault(g, []).append((json.loads(own.read_text()), json.loads(f.read_text())))
    for g, pairs in groups.items():
        own, new = [p[0] for p in pairs], [p[1] for p in pairs]
        algo = "ldpd" if g.startswith("ldpd") else g.split("_", 1)[0]
        paper = PAPER_T2.get((d, algo), {}).get(s)
        ref = f"{paper[0]:.2f} / {paper[1]:.2f} / {paper[2]:.2f}" if paper else ""
        lines.append(
            f"| {cell.replace('_', ' ')} | {g} ({len(pairs)}) | {fmt([e['reward'] for e in own])} | "
            f"**{fmt([e['reward'] for e in new])}** | {pct(own)} / {pct(new)} | "
            f"{sum(e['collision_rate'] for e in own) / len(own):.2f} / "
            f"{sum(e['collision_rate'] for e in new) / len(new):.2f} | "
            f"{sum(e['avg_speed'] for e in own) / len(own):.1f} / "
            f"{sum(e['avg_speed'] for e in new) / len(new):.1f} | {ref} |")
lines += ["", "Success, collision and m/s: the paper's counts / the lineage's counts. Counts: "
          + "; ".join(f"{d}: paper {PAPER_COUNTS[d]}, lineage {COUNTS[d]}" for d in COUNTS) + "."]


lines += ["", "## Trained in the lineage's counts", "",
          "Each group trained and evaluated in MARL_CAVs' counts (`env.traffic=lineage`, or the "
          "same counts as `+env.overrides.cav_range` / `hv_range` before that key; the exact "
          "command in each run's command.txt), paper budget, seeds 0, 2000, 2021. Mean eval "
          "reward of the 3-episode evaluation points over episodes 0-4 000 and over the last "
          "4 000, the final 30 seeds and 300 held-out seeds (`experiments/eval_again.py "
          "--held-out 300`); mean ± 95% interval over the seeds. The teacher "
          "(`driver=expert`, fast: cruise 30 m/s, time gap 0.6 s) on the same 30 and 300 seeds.",
          "", "| cell | method (runs) | 0-4 000 | last 4 000 | final, 30 seeds | 300 held-out "
          "seeds | success (Table I) | collision | m/s | the paper's row (reward / collision / m/s) |",
          "|---|---|---|---|---|---|---|---|---|---|"]
for cell in CELLS:
    s, d = int(cell[1]), cell.split("_", 1)[1]
    base = Path("results/lineage_counts") / cell
    groups = groups_of(cell, "*_lineage_counts_seed*_population", "_seed")
    if not groups:
        continue
    t, th = (base / "expert_fast" / "eval.json"), (base / "expert_fast_heldout_300" / "eval.json")
    if t.exists():
        t = json.loads(t.read_text())
        held = f"{json.loads(th.read_text())['reward']:.1f}" if th.exists() else "missing"
        lines.append(f"| {cell.replace('_', ' ')} | the teacher (`driver=expert`, fast) | | | "
                     f"{t['reward']:.1f} | {held} | {pct([t])} | {t['collision_rate']:.2f} | "
                     f"{t['avg_speed']:.1f} | |")
    for g, runs in groups.items():
        evals, curves, helds = read_runs(runs)
        helds = [h["reward"] for h in helds]
        algo = evals[0]["algo"]
        paper = PAPER_T2.get((d, algo), {}).get(s)
        ref = f"{paper[0]:.2f} / {paper[1]:.2f} / {paper[2]:.2f}" if paper else ""
        t1 = f" ({PAPER_T1[s]['Ours'][('easy', 'medium', 'hard').index(d)]}%)" if algo == "ldpd" else ""
        lines.append(
            f"| {cell.replace('_', ' ')} | {g.replace('_lineage_counts', '')} ({len(runs)}) | "
            f"{fmt([_window_mean(c, 0, 4000) for c in curves])} | "
            f"{fmt([_last_window(c) for c in curves])} | **{fmt([e['reward'] for e in evals])}** | "
            f"{fmt(helds) if len(helds) == len(runs) else 'missing'} | {pct(evals)}{t1} | "
            f"{sum(e['collision_rate'] for e in evals) / len(evals):.2f} | "
            f"{sum(e['avg_speed'] for e in evals) / len(evals):.1f} | {ref} |")

# More training seeds (1000, 3000, 4000) beside a group's 0 / 2000 / 2021, where a cell's order
# rests on one seed: groups ``*_lineage_counts_more_seed*_population``; kept out of the tables
# above and of results/lineage/REPORT.md, whose protocol is the paper's three seeds.
more_rows = []
for cell in CELLS:
    for g, extra in groups_of(cell, "*_lineage_counts_more_seed*_population", "_more_seed").items():
        base_runs = sorted(Path(f"results/paper_{cell}").glob(f"{g}_seed*_population"))
        for part, runs in ((None, base_runs), (None, extra), ("all", base_runs + extra)):
            evals, curves, helds = read_runs(runs)
            # the seeds as the runs say, not as the commands meant
            label = (f"all {len(runs)}" if part else " / ".join(str(e["seed"]) for e in evals))
            held = (f"{fmt([h['reward'] for h in helds])} ({pct(helds)}, "
                    f"{sum(h['collision_rate'] for h in helds) / len(helds):.3f})"
                    if len(helds) == len(runs) else "missing")
            per_seed = " / ".join(f"{e['reward']:.1f}" for e in evals)
            more_rows.append(
                f"| {cell.replace('_', ' ')} | {g.replace('_lineage_counts', '')} | {label} | "
                f"{fmt([_window_mean(c, 0, 4000) for c in curves])} | "
                f"**{fmt([e['reward'] for e in evals])}** ({per_seed}) | {held} |")
if more_rows:
    lines += ["", "## More training seeds", "",
              "Where a cell's order rests on one training seed, the same command with the seeds "
              "1000, 3000, 4000 (`SEEDS=1000,3000,4000`; groups `*_lineage_counts_more_seed*`), "
              "next to the table's 0 / 2000 / 2021 and all six together. The protocol (the tables "
              "above, results/lineage/REPORT.md) stays the paper's three seeds. Mean ± 95% "
              "interval over the training seeds; held-out: 300 seeds (success, collision rate).",
              "", "| cell | method | training seeds | 0-4 000 | final, 30 seeds (per seed) | "
              "300 held-out seeds |", "|---|---|---|---|---|---|", *more_rows]
# Where the curves fall at the end: the last 2 000 episodes against a run's best 2 000 (10
# evaluation points each), every seed trained in these counts. A final checkpoint is a snapshot
# of the curve's end, so a method that peaks and then falls ends under its best (MAPPO, s1 hard)
WIDTH = 2000


def fall_stats(runs):
    """Per seed (in seed order): the best 2 000-episode window's mean eval reward, the last
    one's, the fall between them, and the entropy (first window, last window). Windows are
    counted back from each curve's last point (the final checkpoint's episode)."""
    evals, curves, _ = read_runs(runs)
    curves = [c for _, c in sorted(zip((e["seed"] for e in evals), curves), key=lambda p: p[0])]
    ends = [max(float(row["episode"]) for row in c) for c in curves]
    wins = [[_window_mean(c, e - (k + 1) * WIDTH, e - k * WIDTH)
             for k in range(max(1, int(e // WIDTH)))] for c, e in zip(curves, ends)]
    peak, last = [max(w) for w in wins], [w[0] for w in wins]
    ent = [(_window_mean(c, 0, WIDTH, "entropy"), _window_mean(c, e - WIDTH, e, "entropy"))
           for c, e in zip(curves, ends)]
    return peak, last, [p - q for p, q in zip(peak, last)], ent


def entropy_span(ent) -> str:
    return f"{sum(e[0] for e in ent) / len(ent):.2f} -> {sum(e[1] for e in ent) / len(ent):.2f}"


drop_rows = []
for cell in CELLS:
    for g, runs in groups_of(cell, "*_lineage_counts*_seed*_population", "_lineage_counts").items():
        peak, last, drops, ent = fall_stats(runs)
        drop_rows.append(
            f"| {cell.replace('_', ' ')} | {g} ({len(runs)}) | {fmt(peak)} | {fmt(last)} | "
            f"{' / '.join(f'{x:.0f}' for x in drops)} | {sum(x > 20 for x in drops)} | "
            f"{entropy_span(ent)} |")
lines += ["", "## Where the curves fall at the end", "",
          "Every run trained in these counts (the table's seeds and the more ones): the mean eval "
          "reward of its best 2 000-episode window (10 evaluation points, 30 episodes) against "
          "its last one (the 2 000 episodes up to the final checkpoint), the "
          "fall per seed, how many seeds fall by more than 20, and the policy's entropy in the "
          "first and last windows. A fall is noise below ~10 (a window is 30 episodes).", "",
          "| cell | method (runs) | best window | last window | fall per seed (in seed order) | "
          "falls > 20 | entropy, first -> last window |", "|---|---|---|---|---|---|---|", *drop_rows]
# Checks: a group's command and training seeds with one thing changed (groups
# ``<algo>_recheck_<what>_seed*_population``): a setting, as diagnostics of MAPPO's fall on s1
# hard, or the code, as the learner of the twenty-fifth session. Not default changes: judged on
# the curves and the 300 held-out seeds; the 30 final seeds are reported, never tuned on.
# "recheck" sorts after "lineage_counts": ldpd.report keeps a seed's first run in path order,
# so a run made again with the same command does not replace the original there.
check_rows = []


def seeds_of(runs) -> tuple:
    return tuple(sorted(json.loads((r / "eval.json").read_text())["seed"] for r in runs))


for cell in CELLS:
    arms = groups_of(cell, "*_recheck_*_seed*_population", "_seed")
    for algo in sorted({g.split("_recheck_")[0] for g in arms}):
        trained = [r for pat in ("_lineage_counts_seed", "_lineage_counts_more_seed")
                   for r in sorted(Path(f"results/paper_{cell}").glob(f"{algo}{pat}*_population"))]
        mine = {g.split("_recheck_")[1]: r for g, r in arms.items() if g.split("_recheck_")[0] == algo}
        # one control row per set of training seeds: the defaults' runs with those seeds
        for seeds in sorted({seeds_of(r) for r in mine.values()}):
            control = [r for r in trained if seeds_of([r])[0] in seeds]
            rows = [("control (defaults, the same seeds)", control)] + [
                (name, r) for name, r in mine.items() if seeds_of(r) == seeds]
            for name, runs in rows:
                evals, curves, helds = read_runs(runs)
                peak, last, drops, ent = fall_stats(runs)
                held = (f"{fmt([h['reward'] for h in helds])} ({pct(helds)})"
                        if len(helds) == len(runs) else "missing")
                check_rows.append(
                    f"| {cell.replace('_', ' ')} | {algo} | {name} | "
                    f"{' / '.join(str(x) for x in seeds)} | "
                    f"{fmt([_window_mean(c, 0, 4000) for c in curves])} | {fmt(peak)} | "
                    f"{fmt(last)} | {sum(x > 20 for x in drops)} | {entropy_span(ent)} | "
                    f"{sum(e['avg_speed'] for e in evals) / len(evals):.1f} | "
                    f"{fmt([e['reward'] for e in evals])} | {held} |")
if check_rows:
    lines += ["", "## Checks: one thing changed", "",
              "A group's command and training seeds with one thing changed (the control row: the "
              "defaults' runs with the same seeds; what changed: each run's command.txt): a setting "
              "(`entropy03`: `algo.entropy_coeff=0.03`; `global_reward`: `algo.reward_type=global`; "
              "`lr_half`: `algo.lr=2.5e-4 algo.critic_lr=2.5e-4`), as diagnostics of MAPPO's fall "
              "on s1 hard, or the code (`new_learner`: the learner of commit cab2ff4, the same "
              "math). Not default changes: judged on the curves and the 300 held-out seeds. "
              "Windows as above; m/s on the 30 final seeds.", "",
              "| cell | method | changed | training seeds | 0-4 000 | best window | last window | "
              "falls > 20 | entropy, first -> last window | m/s | final, 30 seeds | "
              "300 held-out seeds (success) |", "|---|---|---|---|---|---|---|---|---|---|---|---|",
              *check_rows]
Path("results/lineage_counts.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))

# the paper's tables and Fig. 4 of the runs trained in these counts: only they are given, so
# the report's protocol is env.traffic=lineage (the teacher's eval in the same counts joins)
lineage = sorted(Path("results").glob("paper_s*/*_lineage_counts_seed*_population"))
lineage += sorted(Path("results").glob("paper_s*/cross/*/*_lineage_counts_seed*"))
lineage += sorted(Path("results/lineage_counts").glob("*/expert_fast"))
print("written", report(lineage, Path("results/lineage")))

# the same, six training seeds, for the cells where three more were trained (the section "More
# training seeds" above): the paper's tables and Fig. 4 of those cells' runs, n = 6
more = sorted(Path("results").glob("paper_s*/*_lineage_counts_more_seed*_population"))
if more:
    cells = {r.parent.name.removeprefix("paper_") for r in more}
    with_more = {(r.parent, r.name.rsplit("_more_seed", 1)[0]) for r in more}
    six = [r for r in lineage if (r.parent, r.name.rsplit("_seed", 1)[0]) in with_more
           or r.name == "expert_fast" and r.parent.name in cells]
    print("written", report(six + more, Path("results/lineage/more_seeds")))

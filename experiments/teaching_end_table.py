"""The teaching-end ablation table of results/README.md (issue 13): per LDPD variant and seed
(0 / 2000 / 2021), the mean eval reward while taught and after, and the policy entropy.
Usage: python3 experiments/teaching_end_table.py [LAST_EPISODE]  (from the repository root)"""
import csv
import statistics as st
import sys

RUNS = {  # variant: its run directories under results/, {} the seed
    "full (default), teacher acting": "results/paper_s1_easy/ldpd_lineage_hv_seed{}_population",
    "full, students acting": "results/paper_s1_easy/ldpd_execute_student_seed{}_population",
    "extra_steps=kl, teacher acting":
        "results/paper_s1_easy/ldpd_extra_steps_kl_seed{}_population",  # whole (5th session)
    "update_epochs=1 update_minibatches=1, teacher acting":
        "results/ablation_teaching_end_partial/ldpd_teach_updates1_seed{}_population",
}
SEEDS = (0, 2000, 2021)


def main(last: int) -> None:
    print(f"| variant | eval reward, episodes 1 000-2 000 (taught) | eval reward, 2 000-{last} "
          f"(after) | entropy at ~1 800 | entropy, 2 000-{last} (min) |")
    print("|---|---|---|---|---|")
    for name, pattern in RUNS.items():
        taught, after, e1800, emin = [], [], [], []
        for seed in SEEDS:
            with open(pattern.format(seed) + "/metrics.csv") as f:
                rows = [(int(r["episode"]), r) for r in csv.DictReader(f)]
            taught.append(st.mean(float(r["eval_reward"]) for e, r in rows if 1000 <= e < 2000))
            after.append(st.mean(float(r["eval_reward"]) for e, r in rows if 2000 <= e <= last))
            e1800.append(next(float(r["entropy"]) for e, r in rows if 1700 <= e < 1900))
            emin.append(min(float(r["entropy"]) for e, r in rows if 2000 <= e <= last))
        one = " / ".join(f"{x:.1f}" for x in taught), " / ".join(f"{x:.1f}" for x in after)
        two = " / ".join(f"{x:.2f}" for x in e1800), " / ".join(f"{x:.2f}" for x in emin)
        print(f"| {name} | {one[0]} | {one[1]} | {two[0]} | {two[1]} |")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 3000)

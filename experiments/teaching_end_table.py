"""The teaching-end ablation table of results/README.md (issue 13): per LDPD variant and seed
(0 / 2000 / 2021), the mean eval reward while taught and after, and the policy entropy.
Usage: python3 experiments/teaching_end_table.py [LAST_EPISODE]  (from the repository root)"""
import csv, statistics as st, sys
runs = {
 "full (default), teacher acting": "results/paper_s1_easy/ldpd_lineage_hv_seed{}_population",
 "full, students acting": "results/paper_s1_easy/ldpd_execute_student_seed{}_population",
 "extra_steps=kl, teacher acting": "results/ablation_teaching_end_partial/ldpd_extra_steps_kl_seed{}_population",
 "update_epochs=1 update_minibatches=1, teacher acting": "results/ablation_teaching_end_partial/ldpd_teach_updates1_seed{}_population",
}
idx = {0: "0_ldpd_s1_easy_seed0", 2000: "1_ldpd_s1_easy_seed2000", 2021: "2_ldpd_s1_easy_seed2021"}
hi = int(sys.argv[1]) if len(sys.argv) > 1 else 3000
print(f"| variant | eval reward, episodes 1 000-2 000 (taught) | eval reward, 2 000-{hi} (after) | entropy at ~1 800 | entropy, 2 000-{hi} (min) |")
print("|---|---|---|---|---|")
for name, pat in runs.items():
    a, b, e18, emin = [], [], [], []
    for s in (0, 2000, 2021):
        d = pat.format(idx[s] if pat.startswith("outputs") else s)
        r = list(csv.DictReader(open(d + "/metrics.csv")))
        a.append(st.mean(float(x["eval_reward"]) for x in r if 1000 <= int(x["episode"]) < 2000))
        b.append(st.mean(float(x["eval_reward"]) for x in r if 2000 <= int(x["episode"]) <= hi))
        e18.append([float(x["entropy"]) for x in r if 1700 <= int(x["episode"]) < 1900][0])
        emin.append(min(float(x["entropy"]) for x in r if 2000 <= int(x["episode"]) <= hi))
    f = lambda v: " / ".join(f"{x:.1f}" for x in v)
    g = lambda v: " / ".join(f"{x:.2f}" for x in v)
    print(f"| {name} | {f(a)} | {f(b)} | {g(e18)} | {g(emin)} |")

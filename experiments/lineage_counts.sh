#!/usr/bin/env bash
# Issue 13: the tables' final checkpoints scored again with MARL_CAVs' traffic counts
# (merge_env_v1.py: easy 1-3 CAVs + 1-3 HVs, medium 2-4 + 2-4, hard 4-6 + 3-5) instead of the
# paper's reading (2-4, 4-6, 6-8 of each), on the same 30 final seeds; the fast expert too.
# Writes results/lineage_counts/<cell>/<group>_seed<S>/eval.json (not read by ldpd.report: a
# checkpoint in another env than it trained in). Usage: experiments/lineage_counts.sh [CELL...]
# (CELL: s1_easy ... s2_hard; default all six); reruns skip what exists.
set -u
cd "$(dirname "$0")/.."
export LITELLM_LOCAL_MODEL_COST_MAP=True OMP_NUM_THREADS=1 WANDB_MODE=disabled MPLBACKEND=Agg
NAMES="maa2c_lineage_end mappo_lineage_end maacktr_lineage_end ldpd_kl_student_fast_expert_lineage_end ldpd_kl_student_fast_expert_update8_lineage_end"
for cell in ${@:-s1_easy s1_medium s1_hard s2_easy s2_medium s2_hard}; do
  case $cell in s[12]_easy|s[12]_medium|s[12]_hard) ;;
    *) echo "lineage_counts: cell $cell: allowed s1_easy s1_medium s1_hard s2_easy s2_medium s2_hard" >&2; exit 2 ;;
  esac
  s=${cell:1:1}; d=${cell#*_}
  # the lineage's counts (ldpd.envs.config.TRAFFIC; before env.traffic these files were made
  # with the same counts as +env.overrides.cav_range / hv_range)
  env_args="env.traffic=lineage record.enabled=false"
  out=results/lineage_counts/$cell/expert_fast
  if [ ! -f "$out/eval.json" ]; then
    cmd=".venv/bin/python -m ldpd.evaluate driver=expert scenario=$s density=$d teacher.expert.cruise_speed=30 teacher.expert.time_gap=0.6 $env_args hydra.run.dir=$out"
    $cmd > /dev/null 2>&1 || echo "failed: $out"
    rm -rf "$out/.hydra/hydra.yaml"; echo "$cmd" > "$out/command.txt"
  fi
  for g in $NAMES; do for seed in 0 2000 2021; do
    run=results/paper_$cell/${g}_seed${seed}_population
    [ -f "$run/checkpoints/last.pt" ] || continue
    out=results/lineage_counts/$cell/${g}_seed$seed
    [ -f "$out/eval.json" ] && continue
    cmd=".venv/bin/python -m ldpd.evaluate checkpoint=$run $env_args hydra.run.dir=$out"
    $cmd > /dev/null 2>&1 || echo "failed: $out"
    rm -rf "$out/.hydra/hydra.yaml"; echo "$cmd" > "$out/command.txt"
  done; done
  echo "$(date -u +%T) $cell done"
done

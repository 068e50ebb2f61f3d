#!/usr/bin/env bash
# Issue 13's ablations on scenario 1 hard, where LDPD leads MAA2C early and at the end: one
# setting of the LDPD variant of the results (`teaching.extra_steps=kl teaching.execute=student`,
# the faster expert) changed at a time, 3 seeds, 5 000 episodes (the early-exploration window,
# episodes 0-4 000, and a margin; nothing in training depends on train.episodes, so the control
# arm is the first 5 000 episodes of results/paper_s1_hard/ldpd_kl_student_fast_expert_lineage_end_*).
# Bit-identity holds on one machine only (results/README.md), so on another VM make the control
# arm again too (ARM=lambda with teaching.lambda0=1,10,100 in the line below).
# One population per arm (one process, one core), in outputs/study/ablation_s1_hard_ARM.
# Usage: ARM=lambda|length|execute|updates experiments/ablation_s1_hard.sh   (rerun to resume)
set -u
cd "$(dirname "$0")/.."
base="teaching.extra_steps=kl teacher.expert.cruise_speed=30 teacher.expert.time_gap=0.6 train.episodes=5000"
case ${ARM:?ARM=lambda|length|execute|updates} in
  lambda) extra="$base teaching.execute=student teaching.lambda0=1,100" ;;   # paper's lambda0: 10
  length) extra="$base teaching.execute=student teaching.episodes=1000,4000" ;;  # paper: 2 000
  execute) extra="$base teaching.execute=teacher" ;;  # the teacher drives while it teaches
  # the extra teaching updates: 2, (4,) 8 epochs x 4 minibatches per taught batch, so 7, (15,)
  # 31 KL-only steps beside the algorithm's own one
  updates) extra="$base teaching.execute=student teaching.update_epochs=2,8" ;;
  *) echo "ARM=$ARM: allowed lambda, length, execute, updates" >&2; exit 2 ;;
esac
NAME=ablation_s1_hard_$ARM ALGOS=ldpd SCENARIO=1 DENSITY=hard EXTRA="$extra" \
  exec experiments/population_study.sh

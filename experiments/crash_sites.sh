#!/usr/bin/env bash
# Where a cell's committed runs crash and where their reward goes: each run's final checkpoint
# evaluated again with recording on (the 30 final seeds; its eval.json must equal the committed
# one), the teacher (the faster expert) too, then `ldpd.replay --crashes` and `ldpd.replay
# --reward-terms` over the 3 seeds of each method. Writes results/paper_CELL/crashes.md and
# results/paper_CELL/reward_terms.md (generated; what they show is in results/README.md).
# Usage: CELL=s1_hard RUNS="ldpd_kl_student_fast_expert_lineage_end maa2c_lineage_end" experiments/crash_sites.sh
set -eu
cd "$(dirname "$0")/.."
export LITELLM_LOCAL_MODEL_COST_MAP=True MPLBACKEND=Agg SDL_AUDIODRIVER=dummy WANDB_MODE=disabled OMP_NUM_THREADS=1
: "${CELL:?CELL=s1_hard (results/paper_CELL)}" "${RUNS:?RUNS=\"run names without _seedS_population\"}"
SEEDS=${SEEDS:-0 2000 2021}
scenario=${CELL:1:1}; density=${CELL#*_}
for r in $RUNS; do for s in $SEEDS; do
  out=outputs/crash/$CELL/${r}_seed$s
  [ -f "$out/eval.json" ] || .venv/bin/python -m ldpd.evaluate \
    checkpoint=results/paper_$CELL/${r}_seed${s}_population hydra.run.dir=$out > /dev/null
  python3 -c "import json,sys; a, b = (json.load(open(p)) for p in sys.argv[1:]); \
assert a['reward'] == b['reward'], f'{sys.argv[1]}: {a[\"reward\"]} != {b[\"reward\"]}'" \
    "$out/eval.json" "results/paper_$CELL/${r}_seed${s}_population/eval.json"
done; done
teacher=outputs/crash/$CELL/expert_fast
[ -f "$teacher/eval.json" ] || .venv/bin/python -m ldpd.evaluate driver=expert scenario=$scenario \
  density=$density teacher.expert.cruise_speed=30 teacher.expert.time_gap=0.6 hydra.run.dir=$teacher > /dev/null
# one block per method (its seeds pooled), then the teacher's; FLAG: --crashes | --reward-terms
# (whose first line, naming the paths, is left out)
blocks() {
  for r in $RUNS; do
    echo; echo "## $r"; echo; echo '```'
    .venv/bin/python -m ldpd.replay $(for s in $SEEDS; do echo outputs/crash/$CELL/${r}_seed$s; done) "$1" \
      | if [ "$1" = --reward-terms ]; then tail -n +2; else cat; fi
    echo '```'
  done
  echo; echo "## the teacher (driver=expert, cruise_speed=30, time_gap=0.6)"; echo; echo '```'
  .venv/bin/python -m ldpd.replay "$teacher" "$1" | if [ "$1" = --reward-terms ]; then tail -n +2; else cat; fi
  echo '```'
}
code=$(git rev-parse --short HEAD)
md=results/paper_$CELL/crashes.md
{ echo "# Where the $CELL final evaluations crash (\`ldpd.replay --crashes\`)"; echo
  echo "Made by \`CELL=$CELL RUNS=\"$RUNS\" experiments/crash_sites.sh\` (code $code): each"
  echo "committed checkpoint evaluated again with recording on (the 30 final seeds, sampled actions; every"
  echo "eval.json equal to the committed one), the teacher (\`driver=expert\`, the faster settings) too, then"
  echo "classified from the MCAP files alone (\`ldpd.crashes\`, docs/record.md). Seeds $SEEDS pooled per method."
  blocks --crashes; } > "$md"
echo "wrote $md"
md=results/paper_$CELL/reward_terms.md
{ echo "# Where the $CELL final evaluations' reward goes (\`ldpd.replay --reward-terms\`)"; echo
  echo "Made by \`CELL=$CELL RUNS=\"$RUNS\" experiments/crash_sites.sh\` (code $code) from"
  echo "the recordings of crashes.md: each episode's evaluation reward split into eq. 2's weighted terms"
  echo "(mean per episode; \`ldpd.reward_terms\`), recomputed from the recorded vehicles and checked"
  echo "against the recorded reward. Seeds $SEEDS pooled per method."
  blocks --reward-terms; } > "$md"
echo "wrote $md"

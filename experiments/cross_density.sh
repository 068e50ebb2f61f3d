#!/usr/bin/env bash
# Tables IV-V: a cell's trained runs evaluated on other densities (the 30 final evaluation
# seeds), into results/<CELL>/cross/<trained>_to_<applied>/<RUN>_seed<S>; finished ones are
# skipped. Usage: CELL=paper_s2_hard RUN=ldpd_kl_student_fast_expert_lineage_end TO="easy medium" \
#   experiments/cross_density.sh
set -u
cd "$(dirname "$0")/.."
export LITELLM_LOCAL_MODEL_COST_MAP=True MPLBACKEND=Agg SDL_AUDIODRIVER=dummy WANDB_MODE=disabled OMP_NUM_THREADS=1
: "${CELL:?CELL=paper_s2_hard (a directory under results/)}" "${RUN:?RUN=<run name without _seed<S>_population>}"
trained=${CELL##*_}
for d in ${TO:-easy medium}; do for s in ${SEEDS:-0 2000 2021}; do
  src=results/$CELL/${RUN}_seed${s}_population
  out=results/$CELL/cross/${trained}_to_$d/${RUN}_seed$s
  [ -f "$out/eval.json" ] && continue
  [ -f "$src/checkpoints/last.pt" ] || { echo "missing: $src/checkpoints/last.pt"; continue; }
  cmd="python -m ldpd.evaluate checkpoint=$src density=$d record.enabled=false hydra.run.dir=$out"
  if .venv/bin/$cmd > /dev/null 2>&1; then
    echo "$cmd" > "$out/command.txt"; echo "done: $d seed $s"
  else echo "failed: $cmd"; fi
done; done

#!/usr/bin/env bash
# Keeps a sweep that has not finished across machines: outputs/ is not kept between sessions,
# so this copies what a resume needs (each run's checkpoints/*.pt, metrics.csv and Hydra
# config; not its MCAP files) into results/parked/NAME, to be committed. `park.sh NAME` parks
# outputs/study/NAME; `park.sh --restore NAME` puts it back, and then the same
# population_study.sh command resumes every run from its last checkpoint.
set -eu
cd "$(dirname "$0")/.."
restore=0
if [ "${1:-}" = "--restore" ]; then restore=1; shift; fi
name=${1:?usage: experiments/park.sh [--restore] NAME}
src=outputs/study/$name; dst=results/parked/$name
if [ $restore = 1 ]; then
  [ -d "$dst" ] || { echo "park: $dst does not exist" >&2; exit 1; }
  [ -e "$src" ] && { echo "park: $src exists already; not overwriting it" >&2; exit 1; }
  mkdir -p "$(dirname "$src")" && cp -r "$dst" "$src"
  echo "restored $dst -> $src"; exit 0
fi
[ -d "$src" ] || { echo "park: $src does not exist" >&2; exit 1; }
rm -rf "$dst"; mkdir -p "$dst"
[ -f "$src/multirun.yaml" ] && cp "$src/multirun.yaml" "$dst/"
for run in "$src"/*/; do
  r=$(basename "$run"); mkdir -p "$dst/$r"
  for f in metrics.csv eval.json; do [ -f "$run/$f" ] && cp "$run/$f" "$dst/$r/"; done
  [ -d "$run/.hydra" ] && cp -r "$run/.hydra" "$dst/$r/"
  if [ -d "$run/checkpoints" ]; then mkdir -p "$dst/$r/checkpoints"; cp "$run"/checkpoints/*.pt "$dst/$r/checkpoints/"; fi
  ep=$(tail -n 1 "$run/metrics.csv" 2>/dev/null | cut -d, -f1)
  echo "parked $r at episode ${ep:-0}"
done
{ echo "# parked $(date -u '+%F %H:%M') UTC at commit $(git rev-parse --short HEAD)"
  echo "# resume: experiments/park.sh --restore $name, then the sweep's own command"; } > "$dst/PARKED.txt"

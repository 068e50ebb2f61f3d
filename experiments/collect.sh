#!/usr/bin/env bash
# Copies a finished run's summary into results/: eval.json, metrics.csv, its composed config and
# overrides, command.txt (the exact command, the code's commit, the wall time) and its final
# checkpoint (checkpoints/last.pt, ~0.5 MB: `python -m ldpd.evaluate checkpoint=DEST_DIR` works).
# Usage: [CODE_COMMIT=abc1234] experiments/collect.sh RUN_DIR DEST_DIR "COMMAND" "NOTE"
set -eu
src=$1; dst=$2; cmd=$3; note=${4:-}
[ -f "$src/eval.json" ] || { echo "collect: $src has no eval.json (not finished)" >&2; exit 1; }
mkdir -p "$dst"
cp "$src/eval.json" "$src/metrics.csv" "$dst/"
cp "$src/.hydra/config.yaml" "$dst/config.yaml"
cp "$src/.hydra/overrides.yaml" "$dst/overrides.yaml"
if [ -f "$src/checkpoints/last.pt" ]; then mkdir -p "$dst/checkpoints"; cp "$src/checkpoints/last.pt" "$dst/checkpoints/"; fi
wall=$(python3 -c "import csv,sys; r=list(csv.DictReader(open('$src/metrics.csv'))); print(round(float(r[-1]['wall_s'])))")
seeds=$(.venv/bin/python -c "from omegaconf import OmegaConf; print(len(OmegaConf.load('$src/.hydra/config.yaml').eval.seeds))")
# CODE_COMMIT=...: the commit whose tree the run started with (default: the one checked out now)
{ echo "# code: commit ${CODE_COMMIT:-$(git rev-parse --short HEAD)} tree ($(date -u +%F)); one core of the shared 2-core CPU"
  [ -n "$note" ] && echo "# $note"
  echo "$cmd"
  echo "# wall time: $wall s of training (evaluations included) + the final ${seeds}-seed evaluation"; } > "$dst/command.txt"
echo "collected $src -> $dst"

#!/bin/bash
# Release r3's runs and evaluations, resumable, seed by seed (as run: H=/work/exp/r3/home, code of this commit):
#
#   bash docs/results/gentle-r3/run.sh H
#
# SUMO's driver on the release's episodes first (val 200, test 1,000); then for S = 1, 2, 3: r3-ppo-sS and
# r3-lfppo-sS trained side by side (1M ticks, the curve's 50 val episodes every 20%), then both evaluated on val
# (200) and test (1,000) side by side. A run with checkpoints resumes from its last; a finished step leaves a
# marker in H/../done and is skipped on the next call.
set -eu
H=$(realpath -m "$1"); M=$(dirname "$H")/done; mkdir -p "$M"
cd "$(dirname "$0")/../../.."
D="${DRIVELOG:-.venv/bin/drivelog}"
RECIPE="--action-set gentle --lane-changes sumo --reward smooth"
expert() {  # SPLIT EPISODES
  [ -e "$M/eval-sumo-$1" ] && return
  $D eval --driver sumo --split "$1" --episodes "$2" --eval-id "sumo-$1-n$2" --quiet --home "$H" --overwrite
  touch "$M/eval-sumo-$1"
}
train() {  # NAME ALGO SEED
  [ -e "$M/train-$1" ] && return
  if [ -d "$H/checkpoints/$1" ]; then $D train --resume "$1" --quiet --home "$H"
  else
    # shellcheck disable=SC2086  # RECIPE is a list of flags
    $D train --algo "$2" --seed "$3" $RECIPE --ticks 1000000 --curve-episodes 50 --curve-every 0.2 \
      --run-name "$1" --quiet --home "$H"
  fi
  touch "$M/train-$1"
}
evals() {  # NAME
  local ckpt split n
  ckpt=$(ls "$H/checkpoints/$1"/iter-*.pt | sort | tail -1)
  for split_n in val:200 test:1000; do
    split=${split_n%:*}; n=${split_n#*:}
    [ -e "$M/eval-$1-$split" ] && continue
    $D eval --checkpoint "$ckpt" --split "$split" --episodes "$n" --eval-id "$1-$split-n$n" --quiet --home "$H" \
      --overwrite
    touch "$M/eval-$1-$split"
  done
}
expert val 200
expert test 1000
for s in 1 2 3; do
  train "r3-ppo-s$s" ppo "$s" & train "r3-lfppo-s$s" lfppo "$s" & wait
  evals "r3-ppo-s$s" & evals "r3-lfppo-s$s" & wait
done
"${PYTHON:-.venv/bin/python}" docs/results/gentle-r3/tables.py --home "$H"

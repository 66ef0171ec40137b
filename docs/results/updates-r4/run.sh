#!/bin/bash
# Release r4's runs and evaluations, resumable, seed by seed (as run: H=/work/exp/r4/home, LEARNERS=ppo, code
# f32cd15; SUMO's test evaluation was left running beside the first two runs, and r4-ppo-s3's test evaluation was
# started by hand beside the others, the same command):
#
#   bash docs/results/updates-r4/run.sh H [LEARNERS]     # LEARNERS: "ppo lfppo" (the default), or one of them
#
# r4 is r3's task and recipe with four episodes an update instead of sixteen (designed on val, issue 30).
# SUMO's driver on the release's episodes first (val 200 beside test 1,000; SUMO_FROM=<r3's home> copies its rows
# from release r3, the same driver on the same episodes); then the learners' r4-<algo>-sS runs for S = 1, 2, 3,
# two at a time (1M ticks, the curve's 50 val episodes every 20%), then each evaluated on val (200) and test
# (1,000), two evaluations at a time. A run with checkpoints resumes from its last; a finished step leaves a marker
# in H/../done and is skipped on the next call.
set -eu
H=$(realpath -m "$1"); M=$(dirname "$H")/done; mkdir -p "$M"
LEARNERS=${2:-ppo lfppo}
cd "$(dirname "$0")/../../.."
D="${DRIVELOG:-.venv/bin/drivelog}"
RECIPE="--action-set gentle --lane-changes sumo --reward smooth --episodes-per-iteration 4"
expert() {  # SPLIT EPISODES
  [ -e "$M/eval-sumo-$1" ] && return
  local from="${SUMO_FROM:-}/tables/evaluations/sumo-$1-n$2.parquet"
  if [ -n "${SUMO_FROM:-}" ] && [ -e "$from" ]; then
    mkdir -p "$H/tables/evaluations" && cp "$from" "$H/tables/evaluations/"
  else
    $D eval --driver sumo --split "$1" --episodes "$2" --eval-id "sumo-$1-n$2" --quiet --home "$H" --overwrite
  fi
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
evals() {  # NAME SPLIT EPISODES
  [ -e "$M/eval-$1-$2" ] && return
  local ckpt
  ckpt=$(ls "$H/checkpoints/$1"/iter-*.pt | sort | tail -1)
  $D eval --checkpoint "$ckpt" --split "$2" --episodes "$3" --eval-id "$1-$2-n$3" --quiet --home "$H" --overwrite
  touch "$M/eval-$1-$2"
}
slot() { while [ "$(jobs -rp | wc -l)" -ge 2 ]; do wait -n; done; }  # two jobs at a time: the machine's cores
runs=()
for s in 1 2 3; do for a in $LEARNERS; do runs+=("$a:$s"); done; done
expert val 200 & expert test 1000 & wait
for r in "${runs[@]}"; do slot; train "r4-${r%:*}-s${r#*:}" "${r%:*}" "${r#*:}" & done; wait
for r in "${runs[@]}"; do
  for split_n in val:200 test:1000; do slot; evals "r4-${r%:*}-s${r#*:}" "${split_n%:*}" "${split_n#*:}" & done
done
wait
"${PYTHON:-.venv/bin/python}" docs/results/updates-r4/tables.py --home "$H"

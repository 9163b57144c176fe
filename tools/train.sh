#!/usr/bin/env bash
# Train a shipped network on the CPU, in the background, from the state the repository commits.
set -euo pipefail
usage() {
  cat <<'TXT'
usage: bash tools/train.sh CONFIG [--resume | --init-from CKPT] [ride-vo train options...]

Trains CONFIG (ride-t, silk-t, ride, ...) in the background with nohup, logging to
OUT/train.log, where OUT is model/training/CONFIG unless OUT=... is set. That folder holds the
run's whole resumable state (last.pt: weights, Adam, scaler, RNG, iteration, best score, data
list), best.pt and the logs; commit it to keep the run (git add model/training/CONFIG).

  bash tools/train.sh ride-t --resume                    # continue the committed run (ride-t's
                                                         # is done at the paper's 100,000;
                                                         # --iterations N extends it)
  bash tools/train.sh ride-t --init-from model/ride-t.pt # new run from the shipped weights
  THREADS=2 bash tools/train.sh ride-t --resume          # torch threads (default 1)
  FOREGROUND=1 bash tools/train.sh ...                   # run in the foreground
  NICE=0 bash tools/train.sh ride-t --resume             # scheduling priority (default 19)
  OUT=model/training/ride-p bash tools/train.sh ride-p --init-from model/ride-t.pt \
    --teacher model/ride-t.pt --keypoint-target peaks    # a lighter trunk: ride-t's pruned
                                                         # fields, distilled from ride-t
                                                         # (resume: --resume for --init-from)

Data: every training source of ../shared/data (or $RIDE_VO_SHARED_DATA): the
cholecystectomy clip (video and frames), scared_d9_640 frames 1-100 (101-191 are evaluation
data, refused by the loader), train_extra/ (593 real endoscopic frames from 10 public
sources, one dataset) and two synthetic renders, made here if absent in checkpoints/synth_train
(not committed; the same seeds remake them exactly). CPU settings: 100 px crops, batch 1
(the paper: 182 px, batch 2; see tools/train_gpu.sh for those on a GPU).

Learning rate (the CPU recipe, RECIPE below; model/MODEL_CARD.md "Learning-rate schedule"):
Adam at a peak of 1e-3, 100 warm-up iterations, cosine decay to 1e-5 over 1,050
iterations, repeated (warm restarts, --schedule-cycle 1050); the committed run's cycles
count from iteration 8,150, a new run's from where it starts. Keypoint labels: --keypoint-target
cycle (the paper's); a candidate gets a finishing phase of about 1,000 iterations on
--keypoint-target peaks from a copy of the state (OUT=... bash tools/train.sh ride-t --resume
--keypoint-target peaks --iterations N; model/MODEL_CARD.md "Keypoint target"). Options after
CONFIG override the recipe, e.g. --lr 1e-4 --lr-schedule constant for the paper's constant
1e-4.
TXT
}
case "${1:-}" in -h|--help|"") usage; exit 0 ;; esac
cd "$(dirname "$0")/.."
CONFIG=$1
shift
DATA=${RIDE_VO_SHARED_DATA:-../shared/data}
SYNTH=${SYNTH:-checkpoints/synth_train}
OUT=${OUT:-model/training/$CONFIG}
for need in "$DATA/laparoscopy_cholecystectomy/endo.mp4" "$DATA/scared_d9_640" "$DATA/train_extra"; do
  [ -e "$need" ] || { echo "train.sh: $need is missing (set RIDE_VO_SHARED_DATA)" >&2; exit 2; }
done
mkdir -p "$OUT" "$SYNTH"
render() {  # name seed motion deform
  if [ ! -f "$SYNTH/$1/groundtruth.txt" ]; then
    rm -rf "${SYNTH:?}/$1"
    .venv/bin/ride-vo synth "$SYNTH/$1" --frames 40 --seed "$2" --motion "$3" --deform "$4" \
      --jpeg --no-depth -q
  fi
}
# the CPU recipe's learning rate: warm restarts of a 1e-3 cosine cycle (see --help)
# (the cycles count from where the schedule first started: a resumed run keeps its start)
# and L_K's cycle labels (the paper's): peaks labels give the best detector after ~1,000
# iterations and flatten it after ~3,000, so they are a finishing phase for a candidate
# (--keypoint-target peaks from a copy of the state), not the run's target
# (model/MODEL_CARD.md "Keypoint target")
RECIPE=(--lr 1e-3 --lr-schedule cosine --warmup 100 --lr-min 1e-5 --schedule-cycle 1050
  --keypoint-target cycle)
render roll_s11 11 roll breathing
render gentle_s12 12 gentle none
cmd=(.venv/bin/ride-vo train --config "$CONFIG"
  --data "$DATA/laparoscopy_cholecystectomy/endo.mp4"
         "$DATA/laparoscopy_cholecystectomy/frames_320x240"
         "$DATA/scared_d9_640:1-100"
         "$SYNTH"
         "$DATA/train_extra"
  --iterations 100000 --out "$OUT" --crop-size 100 --batch 1 --threads "${THREADS:-1}"
  --val-every 100 --val-pairs 6 --checkpoint-every 50 --checkpoint-minutes 5
  --snapshot-every 100 --log-every 10 --no-progress "${RECIPE[@]}" "$@")
if [ -n "${FOREGROUND:-}" ]; then
  exec "${cmd[@]}"
fi
# the lowest CPU priority by default: the run takes an idle core at full speed and yields
# to the tracker, evaluations and benchmarks on a shared machine (NICE=0: normal priority)
nohup nice -n "${NICE:-19}" "${cmd[@]}" >> "$OUT/train.log" 2>&1 &
echo "started $CONFIG pid $! (log $OUT/train.log)"

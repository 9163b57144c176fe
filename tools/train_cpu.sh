#!/usr/bin/env bash
# Background CPU training of a shipped network (issue 5): ride-t, or its upright SiLK-dagger
# counterpart silk-t, trained by the same command on the same data. Resumable:
#   bash tools/train_cpu.sh ride-t            # first start (checkpoints/ride-t)
#   bash tools/train_cpu.sh silk-t --resume   # continue from checkpoints/silk-t/last.pt
#   THREADS=1 bash tools/train_cpu.sh ...     # torch threads (default 2; 1 each for two runs)
# Crop 100 px (64 px maps for ride-t) instead of the paper's 182 px, batch 1 instead of 2:
# on the shared 2-core CPU one iteration took ~70 s at 182 px (the dense 21316^2 score
# matrix dominates), 10-33 s at 118 px and 0.75-13 s at 100 px depending on the load.
# Data: the cholecystectomy clip, frames 1-100 of scared_d9_640 (frames 101-191 are
# evaluation data, excluded by the range and refused by the loader anyway) and synthetic
# renders with seeds the bundled/benchmark sequences do not use, rendered here if absent
# into checkpoints/synth_train/ (not committed; the command below remakes them exactly).
set -euo pipefail
cd "$(dirname "$0")/.."
CONFIG=${1:?usage: train_cpu.sh CONFIG [ride-vo train options...]}
shift
DATA=${RIDE_VO_SHARED_DATA:-../shared/data}
SYNTH=${SYNTH:-checkpoints/synth_train}
OUT=${OUT:-checkpoints/$CONFIG}
mkdir -p "$OUT" "$SYNTH"
render() {  # name seed motion deform
  if [ ! -f "$SYNTH/$1/groundtruth.txt" ]; then
    rm -rf "${SYNTH:?}/$1"
    .venv/bin/ride-vo synth "$SYNTH/$1" --frames 40 --seed "$2" --motion "$3" --deform "$4" \
      --jpeg --no-depth -q
  fi
}
render roll_s11 11 roll breathing
render gentle_s12 12 gentle none
nohup .venv/bin/ride-vo train --config "$CONFIG" \
  --data "$DATA/laparoscopy_cholecystectomy/endo.mp4" \
         "$DATA/laparoscopy_cholecystectomy/frames_320x240" \
         "$DATA/scared_d9_640:1-100" \
         "$SYNTH" \
  --iterations 100000 --out "$OUT" --crop-size 100 --batch 1 --threads "${THREADS:-2}" \
  --val-every 100 --val-pairs 6 --checkpoint-every 50 --checkpoint-minutes 5 \
  --log-every 10 "$@" >> "$OUT/train.log" 2>&1 &
echo "started $CONFIG pid $! (log $OUT/train.log)"

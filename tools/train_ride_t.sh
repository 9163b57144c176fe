#!/usr/bin/env bash
# Background CPU training of the shipped ride-t weights (issue 5). Resumable:
#   bash tools/train_ride_t.sh          # first start
#   bash tools/train_ride_t.sh --resume # continue from checkpoints/ride-t/last.pt
# Crop 100 px (64 px maps) instead of the paper's 182 px, batch 1 instead of 2: on the
# shared 2-core CPU (load average 8-19 from other jobs) one iteration took ~70 s at 182 px
# (the dense 21316^2 score matrix dominates), 10-33 s at 118 px and ~13 s at 100 px.
# Frames 101-191 of scared_d9_640 are evaluation data and are excluded by the range
# :1-100 (the loader refuses them anyway).
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${RIDE_VO_SHARED_DATA:-../shared/data}
OUT=${OUT:-checkpoints/ride-t}
mkdir -p "$OUT"
nohup .venv/bin/ride-vo train --config ride-t \
  --data "$DATA/laparoscopy_cholecystectomy/endo.mp4" \
         "$DATA/laparoscopy_cholecystectomy/frames_320x240" \
         "$DATA/scared_d9_640:1-100" \
  --iterations 100000 --out "$OUT" --crop-size 100 --batch 1 --threads 2 \
  --val-every 100 --val-pairs 6 --checkpoint-every 50 --checkpoint-minutes 5 \
  --log-every 10 "$@" >> "$OUT/train.log" 2>&1 &
echo "started pid $! (log $OUT/train.log)"

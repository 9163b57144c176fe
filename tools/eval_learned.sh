#!/usr/bin/env bash
# The learned rows of docs/RESULTS.md (issue 7): the shipped ride-t and silk-t (plus SIFT,
# and AKAZE where cheap, on the very same pairs) on CPU-sized subsets of each experiment.
# Resumable: a step whose results.json exists is skipped. Logs in OUT/<step>.log.
#   bash tools/eval_learned.sh [OUT]          # default runs/eval_learned
#   MODELS="silk-t" CLASSICAL=0 bash tools/eval_learned.sh runs/eval_silk   # one model only
#   STEPS="temporal_scared rotation_scared" bash tools/eval_learned.sh   # some steps only
# On the 2-core box ride-t at 640x512 takes 6-8 s per image, so the subsets are chosen to
# keep the whole script near an hour; the classical full-protocol tables stay as they are.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/eval_learned}
DATA=${RIDE_VO_SHARED_DATA:-../shared/data}
D9="$DATA/scared_d9_640"
MODELS=${MODELS:-ride-t silk-t}
CLASSICAL=${CLASSICAL:-1}
STEPS=${STEPS:-all}
mkdir -p "$OUT"
feats() {  # learned models (each also with the extra matchers given), then classical ones
  local extra=$1 classical=$2 out="" m x
  for m in $MODELS; do
    out+=" $m"
    for x in $extra; do [ "$m" = ride-t ] && out+=" $m:$x"; done
  done
  [ "$CLASSICAL" = 1 ] && out+=" $classical"
  echo $out
}
step() {  # name, then the ride-vo arguments
  local name=$1
  shift
  if [ -f "$OUT/$name/results.json" ]; then echo "skip $name (done)"; return; fi
  if [ "$STEPS" != all ] && [[ " $STEPS " != *" $name "* ]]; then return; fi
  echo "$(date -u +%H:%M:%S) start $name: ride-vo $*"
  local t0=$SECONDS
  .venv/bin/ride-vo "$@" -o "$OUT/$name" -q > "$OUT/$name.log" 2>&1
  local rc=$?
  echo "$(date -u +%H:%M:%S) end $name: rc $rc in $((SECONDS - t0)) s"
}
step temporal_scared eval pose "$D9" --pairs temporal --frames 1-100 \
  --gt "$D9/pseudo_gt_frames_001-100_tum_mm.txt" --gaps 3 6 --step 20 \
  --rolls 0 45 90 135 180 --features $(feats "" "sift:ratio")
step rotation_scared eval rotation "$D9" --frames 101-191 --count 3 --angle-step 30 \
  --features $(feats dual_softmax "sift akaze")
step stereo_scared eval pose "$D9" --pairs stereo --frames "$(seq -s, 101 10 191)" \
  --features $(feats "" "sift:ratio")
step temporal_synth eval pose sequences/synth_gentle --pairs temporal --gaps 3 6 --step 20 \
  --rolls 0 45 90 135 180 --features $(feats "" "sift:ratio")
step rotation_synth eval rotation sequences/synth_gentle --count 3 --angle-step 30 \
  --features $(feats "" "sift akaze")
step tracking_synth eval tracking --synthetic "$OUT/super_synth" --synthetic-frames 521 \
  --synthetic-size 640x480 --features $(feats dual_softmax sift)
echo "$(date -u +%H:%M:%S) all done"

#!/usr/bin/env bash
# The learned rows of docs/RESULTS.md (issue 7): the shipped ride-t and silk-t (plus SIFT,
# and AKAZE where cheap, on the very same pairs) on CPU-sized subsets of each experiment.
# Resumable: a step whose results.json exists is skipped. Logs in OUT/<step>.log.
#   bash tools/eval_learned.sh [OUT]          # default runs/eval_learned
#   MODELS="silk-t" CLASSICAL=0 bash tools/eval_learned.sh runs/eval_silk   # one model only
#   STEPS="temporal_scared rotation_scared" bash tools/eval_learned.sh   # some steps only
#   PROTOCOL=full CLASSICAL=0 bash tools/eval_learned.sh runs/eval_full   # the full protocols
# PROTOCOL=full runs each experiment exactly as its classical table in docs/RESULTS.md
# (10 frames x 36 angles, 91 stereo pairs, gaps 1/3/6 with 150 or 250 temporal pairs, and
# the generated SCARED keyframe of section 2), so the learned rows sit in those tables;
# CLASSICAL=0 there, because the classical rows of those tables already use the same pairs.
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
PROTOCOL=${PROTOCOL:-subset}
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
wanted() {  # step name: selected by STEPS and not done yet
  [ ! -f "$OUT/$1/results.json" ] && { [ "$STEPS" = all ] || [[ " $STEPS " == *" $1 "* ]]; }
}
step() {  # name, then the ride-vo arguments
  local name=$1
  shift
  if [ -f "$OUT/$name/results.json" ]; then echo "skip $name (done)"; return; fi
  wanted "$name" || return
  echo "$(date -u +%H:%M:%S) start $name: ride-vo $*"
  local t0=$SECONDS
  .venv/bin/ride-vo "$@" -o "$OUT/$name" -q > "$OUT/$name.log" 2>&1
  local rc=$?
  echo "$(date -u +%H:%M:%S) end $name: rc $rc in $((SECONDS - t0)) s"
}
if [ "$PROTOCOL" = full ]; then
  # The learned models with MNN only, and SIFT beside them even with CLASSICAL=0: its
  # numbers must equal those of the classical table, which checks that the pairs are the same.
  if [ "$CLASSICAL" = 1 ]; then POSE="$MODELS sift:ratio orb akaze" ROT="$MODELS sift orb akaze"
  else POSE="$MODELS sift:ratio" ROT="$MODELS sift"; fi
  # Ordered by what ranks the methods first (temporal + rolled, then stereo, keyframe pairs,
  # then the two rotation tables), so a stopped run has the most useful steps done.
  step temporal_scared eval pose "$D9" --pairs temporal --frames 1-100 \
    --gt "$D9/pseudo_gt_frames_001-100_tum_mm.txt" --gaps 1 3 6 --step 10 \
    --rolls 0 45 90 135 180 --features $POSE
  step stereo_scared eval pose "$D9" --pairs stereo --frames 101-191 \
    --features $POSE
  KF="$OUT/synth_keyframe/dataset_synth/keyframe_1"
  if wanted keyframe_synth && [ ! -d "$KF" ]; then  # the generated keyframe of section 2
    .venv/bin/ride-vo synth "$OUT/synth_keyframe" --frames 60 --seed 3 --motion gentle \
      --format scared -q > "$OUT/synth_keyframe.log" 2>&1
  fi
  step keyframe_synth eval pose "$KF" --pairs keyframe --every 10 \
    --features $POSE
  step rotation_scared eval rotation "$D9" --frames 101-191 --count 10 \
    --features $ROT
  step rotation_synth eval rotation sequences/synth_gentle --count 10 --angle-step 30 \
    --features $ROT
  step temporal_synth eval pose sequences/synth_gentle --pairs temporal --gaps 1 3 6 --step 6 \
    --rolls 0 45 90 135 180 --features $POSE
else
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
fi
echo "$(date -u +%H:%M:%S) all done"

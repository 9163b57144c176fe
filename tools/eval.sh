#!/usr/bin/env bash
# Evaluate the shipped learned features: the learned rows of docs/RESULTS.md.
set -uo pipefail
cd "$(dirname "$0")/.."

usage() {
  cat <<'EOF'
Usage: bash tools/eval.sh [OPTIONS] [OUT]
       bash tools/eval.sh quick CHECKPOINT [OUT]
       bash tools/eval.sh diag CHECKPOINT [CROP]

Runs `ride-vo eval` for the learned models (the learned rows of docs/RESULTS.md), with
SIFT beside them on the same pairs: SIFT must reproduce its classical row, which shows
the pairs are the same. Resumable: a step whose OUT/<step>/results.json exists is skipped
(unless it says "status": "interrupted": a step stopped by Ctrl-C or SIGTERM runs again).
Logs in OUT/<step>.log. OUT defaults to runs/eval.

Options:
  --protocol full|subset  full (default): each experiment's protocol as in its
                          docs/RESULTS.md table (10 frames x 36 angles, 91 stereo pairs,
                          gaps 1/3/6 with 150 or 250 temporal pairs, the generated SCARED
                          keyframe) plus the tissue-tracking step.
                          subset: CPU-sized subsets of each (3 frames x 12 angles, 10
                          stereo pairs, 50 temporal pairs), with dual-softmax for ride-t.
  --models "M ..."        learned models (default: "ride-t silk-t")
  --no-classical          no ORB / AKAZE (SIFT still runs beside the models in the full
                          protocol); the classical tables already exist
  --steps "S ..."         only these steps: temporal_scared stereo_scared keyframe_synth
                          rotation_scared rotation_synth temporal_synth tracking_synth
  --data DIR              the shared data folder (default: $RIDE_VO_SHARED_DATA or
                          ../shared/data)
  -h, --help              this text

  quick CHECKPOINT [OUT]  the fixed quick protocol that every checkpoint gets (the model
                          card's learning curve): the checkpoint (.pt, or an .onnx with its
                          sidecar) as its network name, on `ride-vo eval rotation
                          ../shared/data/scared_d9_640 --frames 101-191 --count 3
                          --angle-step 15` (3 held-out frames x 24 angles, full size, MNN),
                          with argmax, continuous and peak alignment (one network pass);
                          prints MMA@3 over all angles, off-grid (15 deg or more
                          from a multiple of 45) and at quarter turns, and writes
                          OUT/quick.json (default
                          runs/quick/<checkpoint name>). RIDE_VO_THREADS sets the threads.
  diag CHECKPOINT [CROP]  matching diagnostics of a checkpoint on its training run's
                          validation pairs, with and without group alignment
                          (tools/eval_diag.py; the model card's diagnostics tables)

Examples:
  bash tools/eval.sh --protocol full --models ride-t --no-classical runs/eval_full_ride-t
  bash tools/eval.sh --protocol subset --models ride-t --steps rotation_scared runs/eval_sub
  bash tools/eval.sh diag model/ride-t.pt

On the 2-core CPU, beside a training run, ride-t at 640x512 takes about 3-8 s per image
(by machine and load): the full protocol runs for a few hours per model, the subsets for
about an hour, the quick protocol for about 10 minutes (the three alignment modes share each
image's network pass); the full rotation step with both modes took 47 min.
EOF
}

if [ "${1:-}" = quick ]; then
  shift
  CK=${1:?usage: bash tools/eval.sh quick CHECKPOINT [OUT]}
  [ -f "$CK" ] || { echo "eval.sh quick: $CK does not exist" >&2; exit 2; }
  QOUT=${2:-runs/quick/$(basename "${CK%.*}")}
  DATA=${RIDE_VO_SHARED_DATA:-../shared/data}
  mkdir -p "$QOUT/model"
  case "$CK" in
    *.onnx) NAME=$(.venv/bin/python -c "import json,sys;print(json.load(open(sys.argv[1][:-5]+'.json'))['name'])" "$CK") || exit 2
            cp "$CK" "$QOUT/model/$NAME.onnx"; cp "${CK%.onnx}.json" "$QOUT/model/$NAME.json" ;;
    *) NAME=$(.venv/bin/python -c "import sys,torch;print(torch.load(sys.argv[1],weights_only=False)['config']['name'])" "$CK") || exit 2
       .venv/bin/ride-vo export "$CK" -o "$QOUT/model/$NAME.onnx" --overwrite >/dev/null || exit 2 ;;
  esac
  RIDE_VO_MODEL_DIR=$QOUT/model .venv/bin/ride-vo eval rotation "$DATA/scared_d9_640" \
    --frames 101-191 --count 3 --angle-step 15 --features "$NAME" --alignment argmax continuous peak \
    -q -o "$QOUT/rotation" > "$QOUT/rotation.log" 2>&1 || { tail -3 "$QOUT/rotation.log" >&2; exit 1; }
  exec .venv/bin/python - "$CK" "$QOUT" <<'PY'
import json, sys
from pathlib import Path

ck, out = sys.argv[1], Path(sys.argv[2])
res = json.loads((out / "rotation" / "results.json").read_text())["results"]
summary = {"checkpoint": ck, "protocol": "eval rotation scared_d9_640 --frames 101-191 --count 3 --angle-step 15, MNN, full size"}
for label, r in res.items():
    by = r["by_offset"]
    pick = lambda g: by[g]["mma"][next(iter(by[g]["mma"]))] if g in by else None  # noqa: E731
    summary[label] = {"mma3_all": pick("all"), "mma3_off_grid": pick("off-grid"),
                      "mma3_quarter_turns": pick("quarter turns"),
                      "correct_per_pair": by["all"]["correct"], "matches_per_pair": r["mean_matches"]}
(out / "quick.json").write_text(json.dumps(summary, indent=2) + "\n")
for label, v in summary.items():
    if isinstance(v, dict):
        print(f"{label}: MMA@3 all {v['mma3_all']:.3f}, off-grid {v['mma3_off_grid']:.3f}, "
              f"quarter turns {v['mma3_quarter_turns']:.3f}, correct/pair {v['correct_per_pair']:.0f}")
PY
fi

if [ "${1:-}" = diag ]; then
  shift
  exec .venv/bin/python tools/eval_diag.py "$@"
fi

# Defaults; the environment variables of the earlier script are still honoured.
MODELS=${MODELS:-ride-t silk-t}
CLASSICAL=${CLASSICAL:-1}
STEPS=${STEPS:-all}
PROTOCOL=${PROTOCOL:-full}
DATA=${RIDE_VO_SHARED_DATA:-../shared/data}
OUT=""
while [ $# -gt 0 ]; do
  case "$1" in
    -h|--help) usage; exit 0 ;;
    --protocol) PROTOCOL=${2:?--protocol needs full or subset}; shift 2 ;;
    --models) MODELS=${2:?--models needs a list}; shift 2 ;;
    --no-classical) CLASSICAL=0; shift ;;
    --steps) STEPS=${2:?--steps needs a list}; shift 2 ;;
    --data) DATA=${2:?--data needs a folder}; shift 2 ;;
    -*) echo "unknown option $1 (see --help)" >&2; exit 2 ;;
    *) OUT=$1; shift ;;
  esac
done
case "$PROTOCOL" in full|subset) ;; *) echo "--protocol must be full or subset" >&2; exit 2 ;; esac
OUT=${OUT:-runs/eval}
D9="$DATA/scared_d9_640"
mkdir -p "$OUT"

feats() {  # learned models (ride-t also with the extra matchers given), then classical ones
  local extra=$1 classical=$2 out="" m x
  for m in $MODELS; do
    out+=" $m"
    for x in $extra; do [ "$m" = ride-t ] && out+=" $m:$x"; done
  done
  [ "$CLASSICAL" = 1 ] && out+=" $classical"
  echo $out
}
finished() {  # step name: its results.json is there and not that of an interrupted run
  [ -f "$OUT/$1/results.json" ] && ! grep -q '"status": "interrupted"' "$OUT/$1/results.json"
}
wanted() {  # step name: selected by STEPS and not done yet
  ! finished "$1" && { [ "$STEPS" = all ] || [[ " $STEPS " == *" $1 "* ]]; }
}
step() {  # name, then the ride-vo arguments
  local name=$1
  shift
  if finished "$name"; then echo "skip $name (done)"; return; fi
  wanted "$name" || return
  echo "$(date -u +%H:%M:%S) start $name: ride-vo $*"
  local t0=$SECONDS
  .venv/bin/ride-vo "$@" -o "$OUT/$name" -q > "$OUT/$name.log" 2>&1
  local rc=$?
  echo "$(date -u +%H:%M:%S) end $name: rc $rc in $((SECONDS - t0)) s"
}

if [ "$PROTOCOL" = full ]; then
  # The learned models with MNN only, and SIFT beside them even without the classical
  # methods: its numbers must equal those of the classical table.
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
  if wanted keyframe_synth && [ ! -d "$KF" ]; then  # the generated keyframe of RESULTS 2b
    .venv/bin/ride-vo synth "$OUT/synth_keyframe" --frames 60 --seed 3 --motion gentle --overwrite \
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
fi
# Tissue tracking (RESULTS 4b) is the same in both protocols: a fresh render, with SIFT
# (always in the full protocol, as above).
if [ "$PROTOCOL" = full ]; then TRACK=$(CLASSICAL=1 feats dual_softmax sift)
else TRACK=$(feats dual_softmax sift); fi
step tracking_synth eval tracking --synthetic "$OUT/super_synth" --synthetic-frames 521 \
  --synthetic-size 640x480 --features $TRACK
echo "$(date -u +%H:%M:%S) all done"

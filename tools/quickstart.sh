#!/usr/bin/env bash
# Install ride-vo into .venv (tools/install.sh) and track the bundled sample sequence.
# Writes runs/<sample-name>/: trajectory.txt, keyframes.txt, points.ply, summary.json and
# run.rrd (open it with `.venv/bin/rerun runs/<sample-name>/run.rrd`).
# Extra arguments go to `ride-vo run`, e.g. `bash tools/quickstart.sh --features orb`.
# Without a bundled sample in sequences/, a small synthetic sequence is rendered first.
set -euo pipefail
usage() {
  cat <<'TXT'
usage: bash tools/quickstart.sh [ride-vo run options]

Installs ride-vo into .venv (bash tools/install.sh), then tracks the bundled sample sequence
in sequences/ (without one: renders a small synthetic sequence into runs/quickstart_synth
first) with `ride-vo run`. Writes runs/<sample-name>/: trajectory.txt, keyframes.txt,
points.ply, summary.json and run.rrd (open it with .venv/bin/rerun runs/<sample-name>/run.rrd).
Its arguments go to `ride-vo run`, e.g. --features orb (`.venv/bin/ride-vo run --help`).
TXT
}
for arg in "$@"; do
  case "$arg" in -h|--help) usage; exit 0 ;; esac
done
cd "$(dirname "$0")/.."
bash tools/install.sh
if compgen -G "sequences/*/left" > /dev/null; then
    .venv/bin/ride-vo run "$@"
else
    sample=runs/quickstart_synth
    if [ ! -f "$sample/groundtruth.txt" ]; then
        echo "no sample in sequences/: rendering a synthetic one into $sample"
        .venv/bin/ride-vo synth "$sample" --frames 30 --size 320x256 --no-depth -q --overwrite
    fi
    .venv/bin/ride-vo run "$sample" "$@"
fi

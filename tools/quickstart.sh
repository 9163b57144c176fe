#!/usr/bin/env bash
# Install ride-vo into .venv (tools/install.sh) and track the bundled sample sequence.
# Writes runs/<sample-name>/: trajectory.txt, keyframes.txt, points.ply, summary.json and
# run.rrd (open it with `.venv/bin/rerun runs/<sample-name>/run.rrd`).
# Extra arguments go to `ride-vo run`, e.g. `bash tools/quickstart.sh --features orb`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/install.sh
.venv/bin/ride-vo run "$@"

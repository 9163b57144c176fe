#!/usr/bin/env bash
# Create .venv and install ride-vo with the training and test extras.
# torch is pinned to 2.13.0 first: on the project's machines that is a CPU build on disk;
# an unpinned torch would pull a multi-GB CUDA build.
set -euo pipefail
usage() {
  cat <<'TXT'
usage: bash tools/install.sh

Creates .venv (with $PYTHON, default python3) unless it exists, then installs into it:
pip upgraded, torch==2.13.0 (a CPU build), and ride-vo editable with its training and
test extras (pip install -e ".[train,test]"). Takes no arguments.
TXT
}
for arg in "$@"; do
  case "$arg" in
    -h|--help) usage; exit 0 ;;
    *) echo "install.sh: unknown argument '$arg' (it takes none)" >&2; usage >&2; exit 2 ;;
  esac
done
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[train,test]"
echo "ride-vo installed in .venv ($(.venv/bin/ride-vo --version))"

#!/usr/bin/env bash
# Install (if needed) and run the whole test suite. Data-dependent tests read
# ../shared/data (or $RIDE_VO_SHARED_DATA) and skip with a reason when it is absent.
set -euo pipefail
usage() {
  cat <<'TXT'
usage: bash tools/test.sh [pytest options]

Installs ride-vo into .venv if needed (bash tools/install.sh), runs ruff check and ruff
format --check on ride_vo, tests and tools, then the test suite with pytest -q and these
options, e.g. -x -k tracker (pytest's own: .venv/bin/python -m pytest --help). Data-dependent
tests read ../shared/data (or $RIDE_VO_SHARED_DATA) and skip with a reason when it is absent.
Exit status: pytest's (1 when it collects no tests), or ruff's when ruff fails.
TXT
}
for arg in "$@"; do
  case "$arg" in -h|--help) usage; exit 0 ;; esac
done
cd "$(dirname "$0")/.."
bash tools/install.sh
export RIDE_VO_SHARED_DATA=${RIDE_VO_SHARED_DATA:-$(cd .. && pwd)/shared/data}
.venv/bin/ruff check ride_vo tests tools
.venv/bin/ruff format --check ride_vo tests tools
set +e
.venv/bin/python -m pytest -q "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then echo "pytest collected no tests: failing"; exit 1; fi
exit "$rc"

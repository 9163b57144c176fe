#!/usr/bin/env bash
# Install (if needed) and run the whole test suite. Data-dependent tests read
# ../shared/data (or $RIDE_VO_SHARED_DATA) and skip with a reason when it is absent.
set -euo pipefail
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

#!/usr/bin/env bash
# Ship the best ride-t checkpoint (see tools/ship_model.sh).
exec bash "$(dirname "$0")/ship_model.sh" "${1:-checkpoints/ride-t}"

#!/usr/bin/env bash
# The shipped ride-t run (issue 5); see tools/train_cpu.sh for the data and settings.
#   bash tools/train_ride_t.sh          # first start
#   bash tools/train_ride_t.sh --resume # continue from checkpoints/ride-t/last.pt
exec bash "$(dirname "$0")/train_cpu.sh" ride-t "$@"

#!/usr/bin/env bash
# Ship a training run's checkpoint as the packaged model.
set -euo pipefail
usage() {
  cat <<'TXT'
usage: bash tools/ship.sh CONFIG [--run DIR] [--checkpoint FILE]

Ships CONFIG's checkpoint (default: the run's best.pt by validation loss, in
model/training/CONFIG; --checkpoint picks another, e.g. a snapshot the quick protocol chose):
  ride_vo/models/CONFIG.onnx + CONFIG.json  ONNX (raw layout) and sidecar, package data the
                                            wheel carries (ride_vo.features.packaged_model_dir())
  model/CONFIG.pt                           the weights as a ride-vo checkpoint
  model/train_logs/CONFIG/                  train.csv, val.csv, config.json and curves.png
Add the checkpoint's row to model/MODEL_CARD.md (quick protocol, tracker ratio) when shipping.
TXT
}
case "${1:-}" in -h|--help|"") usage; exit 0 ;; esac
cd "$(dirname "$0")/.."
CONFIG=$1
shift
RUN=model/training/$CONFIG
CKPT=
while [ $# -gt 0 ]; do
  case "$1" in
    --run) RUN=$2; shift 2 ;;
    --checkpoint) CKPT=$2; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "ship.sh: unknown option $1" >&2; usage >&2; exit 2 ;;
  esac
done
CKPT=${CKPT:-$RUN/best.pt}
[ -f "$CKPT" ] || { echo "ship.sh: $CKPT does not exist" >&2; exit 2; }
.venv/bin/python - "$CONFIG" "$RUN" "$CKPT" <<'PY'
import shutil, sys
from pathlib import Path

from ride_vo.features import packaged_model_dir
from ride_vo.ride import export as ex
from ride_vo.ride.train.plots import plot_curves

config, run, ckpt = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
ck = ex.read_checkpoint(ckpt)
model = ex.model_from_checkpoint_dict(ck, str(ckpt))
name = model.config.name
if name != config:
    sys.exit(f"ship.sh: {ckpt} holds {name}, not {config}")
info = ex.checkpoint_info(ck)
info["source_checkpoint"] = f"{run.name}/{ckpt.relative_to(run) if ckpt.is_relative_to(run) else ckpt.name}"
if (run / "last.pt").exists():
    last = ex.read_checkpoint(run / "last.pt")
    info["run_iterations_at_ship"] = int(last["iteration"])
    info["run_elapsed_s_at_ship"] = float(last.get("elapsed_s", 0.0))
ex.save_checkpoint(model, f"model/{name}.pt", info=info)
ex.export_onnx(model, packaged_model_dir() / f"{name}.onnx", training=info)
logs = Path("model/train_logs") / name
logs.mkdir(parents=True, exist_ok=True)
import csv
for f in ("train.csv", "val.csv"):  # the run's rows, after the logs' earlier history
    if not (run / f).exists():
        continue
    with (run / f).open() as fh:
        reader = csv.DictReader(fh)
        header, rows = list(reader.fieldnames or []), list(reader)
    earlier = []
    if (logs / f).exists() and rows:  # e.g. the iterations before an --init-from
        with (logs / f).open() as fh:
            earlier = [r for r in csv.DictReader(fh) if int(r["iteration"]) < int(rows[0]["iteration"])]
    with (logs / f).open("w", newline="") as fh:
        w = csv.DictWriter(fh, header, restval="", extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        w.writerows(earlier + rows)
if (run / "config.json").exists():
    shutil.copy(run / "config.json", logs / "config.json")
plot_curves(logs, logs / "curves.png")
print(f"shipped {name} from {ckpt}: iteration {info.get('iteration')}, "
      f"run at {info.get('run_iterations_at_ship')} iterations")
PY

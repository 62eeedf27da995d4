#!/usr/bin/env bash
# Train OAMatcher for at most ~9 minutes on one GPU; checkpoint and log into OUT.
#
#   python pipelines/train_device_data.py outputs/device_data   # here, once
#   pipelines/train_device.sh outputs/device_data "$OUT"         # on the device
#
# DATA is a folder inside the working tree (git-ignored, carried to the device):
# DATA/photos (homography pairs) and, when present, DATA/scenes (reconstructed
# scenes: depth supervision, `--preset colmap`). The run starts from the shipped
# weights, mixes homography, synthetic-depth and scene batches with the wide
# augmentations of the campaign, and stops after TRAIN_DEVICE_MINUTES (8) minutes
# of training, leaving time for start-up and validation. OUT receives model.pt,
# last.pt, losses.jsonl, val.jsonl and train.log.
#
# TRAIN_DEVICE_TINY=1 runs a tiny configuration (CPU, seconds): the test of this
# script. PYTHON picks the interpreter (default python3).
set -euo pipefail

if [ $# -ne 2 ]; then
  echo "usage: $0 DATA OUT" >&2
  exit 2
fi
DATA=$1
OUT=$2
HERE=$(cd "$(dirname "$0")/.." && pwd)
PY=${PYTHON:-python3}
export PYTHONPATH="$HERE${PYTHONPATH:+:$PYTHONPATH}"

if [ ! -d "$DATA/photos" ]; then
  echo "$DATA/photos does not exist; make DATA with pipelines/train_device_data.py" >&2
  exit 2
fi
KIND=homography+synthetic
SCENES=()
if [ -d "$DATA/scenes" ]; then
  KIND=homography+synthetic+colmap
  SCENES=(--scenes "$DATA/scenes")
fi

if [ "${TRAIN_DEVICE_TINY:-0}" = "1" ]; then
  SIZE=(--size 64x96 --max-side 96 --steps 2 --batch-size 1 --max-matches 32
        --val-pairs 1 --validate-every 2 --log-every 1 --precision fp32
        --workers 0 --threads 1 --device cpu)
else
  SIZE=(--size 480x640 --max-side 640 --steps 100000 --batch-size 8
        --max-matches 2048 --val-pairs 16 --validate-every 500 --log-every 20
        --precision auto --workers 12 --lr 1e-3 --warmup-steps 100
        --decay-every 2000 --max-minutes "${TRAIN_DEVICE_MINUTES:-8}")
fi

mkdir -p "$OUT"
# Ctrl-C or a scheduler's SIGTERM reaches the whole process group: tee ignores
# them, so that the trainer's last lines and the checkpoint it writes on them are
# not cut off by a closed pipe, and this script waits for the trainer to end and
# exits with its status. The log is appended to: a rerun resumes the run.
trap : INT TERM
"$PY" -m oamatcher_sfm.cli train --preset homography --kind "$KIND" \
  --data "$DATA/photos" "${SCENES[@]}" --out "$OUT" \
  --init "$HERE/oamatcher_sfm/weights/oamatcher_default.pt" \
  --rotation 90 --perspective 0.3 --zoom 4 "${SIZE[@]}" 2>&1 \
  | (trap '' INT TERM; exec tee -a "$OUT/train.log")

#!/usr/bin/env bash
# Training on a GPU machine, from a copy of this tree:
#   bash scripts/train_on_device.sh   -> $OUT/model.pt and model_averaged.pt (project format, float16), log.csv,
#                                        previews/
# It resumes from the committed default weights. Score both checkpoints on the validation scenes
# (benchmarks/error_sources.py) and copy the better one to riav_core/weights/riav_default.pt.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
out="${OUT:-runs/gpu}"
python -m pip install -q torch==2.13.0 numpy opencv-python-headless mcap pyyaml 2>/dev/null || true
python -m pip install -q --no-deps -e . >/dev/null
nvidia-smi --query-gpu=name,memory.total --format=csv || true
python -m riav_core.train.cli --config config/train/gpu.yaml -s out_dir="$out" -s resume=false

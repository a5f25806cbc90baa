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
# The real RedKitchen frames join the synthetic rooms when they are here (the device reaches no network: carry
# data/real/redkitchen, or run scripts/fetch_real_data.sh where it can); frames 800-999 stay held out.
real=()
if [[ -f data/real/redkitchen/camera-intrinsics.txt ]]; then
  real=(-s real_data=rgbd_folder:data/real/redkitchen@0:800 -s real_share=0.25
        -s registration=config/real/redkitchen_registration.json)
  echo "training on synthetic rooms + RedKitchen frames 0-799"
else
  echo "data/real/redkitchen is absent: training on synthetic rooms only"
fi
python -m riav_core.train.cli --config config/train/gpu.yaml -s out_dir="$out" -s resume=false "${real[@]}"

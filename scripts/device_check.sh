#!/usr/bin/env bash
# GPU readiness in one prepared run on a CUDA machine (at most about 10 minutes), one table at the end:
#   bash scripts/device_check.sh          -> $OUT/device_check.md (the table), $OUT/*.json and *.log beside it
# 1. the CUDA-marked tests (test/test_cuda.py);
# 2. torch fp32 and bf16 latency, full and base, T = 8, 12, 24 at 320x256, with peak GPU memory;
# 3. onnxruntime with the CUDA and the TensorRT providers, where this onnxruntime build has them (T = 12).
# Every step has its own time limit; a step that fails or runs out of time leaves a note in the table and the
# script goes on. Uses the python on PATH (set PYTHON to choose another) with its own torch build.
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
out="${OUT:-runs/device_check}"
py="${PYTHON:-python}"
mkdir -p "$out"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"  # the tree as it is: nothing to install, no network needed

{
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>&1 | head -1
  "$py" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'available', torch.cuda.is_available())"
  "$py" -c "import onnxruntime as o; print('onnxruntime', o.__version__, o.get_available_providers())" 2>&1 | tail -1
} > "$out/machine.txt"
cat "$out/machine.txt"

timeout 90 "$py" -m pytest -q -m cuda test/test_cuda.py -p no:cacheprovider > "$out/cuda_tests.log" 2>&1
echo "cuda tests: exit $? ($(tail -1 "$out/cuda_tests.log"))" | tee "$out/cuda_tests.txt"

bench() {  # name, time limit (s), bench_model.py arguments...
  local name="$1" limit="$2"
  shift 2
  timeout "$limit" "$py" benchmarks/bench_model.py --device cuda --sizes 320x256 --repeats 5 \
    --json "$out/$name.json" "$@" > "$out/$name.log" 2>&1 || echo "$name: exit $?" >> "$out/notes.txt"
}
bench torch_fp32 90 --variants full,base --iters 8,12,24 --precision fp32
bench torch_bf16 90 --variants full,base --iters 8,12,24 --precision bf16
if "$py" -c "import onnxruntime as o, sys; sys.exit('CUDAExecutionProvider' not in o.get_available_providers())" 2>/dev/null; then
  RIAV_BENCH_ORT_PROVIDERS=CUDAExecutionProvider bench ort_cuda 130 --variants full,base --iters 12 --onnxruntime
fi
if "$py" -c "import onnxruntime as o, sys; sys.exit('TensorrtExecutionProvider' not in o.get_available_providers())" 2>/dev/null; then
  # The TensorRT engine build dominates the first call; it is cached under the benchmark's temporary directory.
  RIAV_BENCH_ORT_PROVIDERS=TensorrtExecutionProvider,CUDAExecutionProvider bench ort_tensorrt 150 \
    --variants base,full --iters 12 --repeats 3 --onnxruntime
fi

"$py" - "$out" <<'PY' | tee "$out/device_check.md"
import json, sys
from pathlib import Path

out = Path(sys.argv[1])
print("machine: " + " | ".join(Path(out, "machine.txt").read_text().split("\n")).strip(" |"))
print(Path(out, "cuda_tests.txt").read_text().strip())
print()
print("| variant | T | backend | precision | latency (ms) | peak GPU memory (MB) | first call (s) |")
print("|---|---|---|---|---|---|---|")
for name in ("torch_fp32", "torch_bf16", "ort_cuda", "ort_tensorrt"):
    path = out / f"{name}.json"
    if not path.exists():
        continue
    for r in json.loads(path.read_text()):
        if name.startswith("torch"):
            print(f"| {r['variant']} | {r['iters']} | torch | {r['precision']} | {r['seconds'] * 1e3:.1f} | "
                  f"{r.get('peak_gpu_mb', float('nan')):.0f} | - |")
        else:
            print(f"| {r['variant']} | {r['iters']} | onnxruntime {r['ort_provider']} | fp32 | "
                  f"{r['ort_seconds'] * 1e3:.1f} | - | {r['ort_first_call_s']:.1f} |")
            print(f"| {r['variant']} | {r['iters']} | torch (same run) | fp32 | "
                  f"{r['torch_seconds_interleaved'] * 1e3:.1f} | - | - |")
notes = out / "notes.txt"
if notes.exists():
    print("\nsteps that failed or ran out of time: " + "; ".join(notes.read_text().split("\n")).strip("; "))
PY

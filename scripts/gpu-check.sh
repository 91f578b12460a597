#!/usr/bin/env bash
# A short, prepared GPU check: one small spec (the quickstart cut down: two tasks, two demos each)
# through collect → pretrain → fit-retriever on `cuda` in bf16, then one chunk timed with
# ravla.load_policy on the GPU. Prints the raw numbers; save them under docs/benchmarks/raw/.
#
#   bash scripts/gpu-check.sh                 # on a GPU machine (a few minutes; collect is on the CPU)
#   DEVICE=cpu bash scripts/gpu-check.sh      # the same steps on the CPU (a dry run of the script)
#
# Without a GPU (and DEVICE unset) it stops at once with a message saying so, status 1.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
DEVICE=${DEVICE:-cuda}
PRECISION=${PRECISION:-bf16}
NAME=${NAME:-gpu-check}

if [ "$DEVICE" != "cpu" ]; then
  if ! "$PY" - <<'EOF'
import sys, torch
n = torch.cuda.device_count() if torch.cuda.is_available() else 0
if n == 0:
    print(f"gpu-check: no CUDA GPU present (torch {torch.__version__} sees 0 devices; "
          f"built with CUDA {torch.version.cuda or 'none'}): nothing to check on this machine", file=sys.stderr)
    sys.exit(1)
print(f"gpu-check: {n} CUDA device(s), {torch.cuda.get_device_name(0)}, torch {torch.__version__}")
EOF
  then
    exit 1
  fi
fi

export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
start=$(date +%s)
"$PY" -m ravla compose configs/quickstart.yaml -o name="$NAME" -o device="$DEVICE" -o precision="$PRECISION" \
  -o 'tasks.train=[open-drawer, press-button]' -o source.demos_per_task=2 -o context.demos_per_task=2 \
  -o pretrain.steps=200 -o fit_retriever.steps=50 -o fit_policy.steps=0 \
  -o 'methods=[{name: vanilla, grounding: {kind: none}}]' --until fit-policy --force pretrain
echo "gpu-check: compose wall $(( $(date +%s) - start ))s"

"$PY" - "$NAME" "$DEVICE" "$PRECISION" <<'EOF'
import json, statistics, sys, time
from pathlib import Path

import numpy as np
import torch

import ravla
from ravla.store import open_store

name, device, precision = sys.argv[1:4]
store = Path("stores") / name
m = json.loads((store / "pretrain" / "manifest.json").read_text())
s = m["summary"]
print(f"gpu-check: pretrain {s['steps']} steps on {device} in {precision}: {m['seconds']:.1f}s "
      f"({m['seconds'] / max(s['steps'], 1) * 1e3:.1f} ms/step), loss {s['loss_first']:.4f} -> {s['loss_last']:.4f}")
policy = ravla.load_policy(store, "vanilla", device=device, precision=precision)
params = {t.device.type for mod in (policy.backbone, policy.head) for t in mod.parameters()}
eps = open_store(store).episodes
ep = eps.get(eps.select(split="context")[0])
obs = {"images": {c: ep.image(c)[0] for c in ep.cameras}, "state": ep.data["state"][0],
       "instruction": ep.meta.instruction}
for _ in range(5):
    policy.infer(obs)
times = []
for _ in range(30):
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    out = policy.infer(obs)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    times.append(time.perf_counter() - t0)
assert np.isfinite(out["actions"]).all()
print(f"gpu-check: parameters on {sorted(params)}; one chunk {out['actions'].shape} on {device} in {precision}: "
      f"median {statistics.median(times) * 1e3:.2f} ms, min {min(times) * 1e3:.2f} ms over {len(times)}")
if device.startswith("cuda"):
    print(f"gpu-check: peak GPU memory {torch.cuda.max_memory_allocated() / 2**20:.0f} MiB")
EOF

#!/usr/bin/env bash
# The GPU checks, as one prepared run (under 8 minutes on one GPU):
#   1. EGL rendering: which GL renderer pvbench gets (the NVIDIA driver on a GPU machine), and its speed;
#   2. the paper profile: training images/s of each variant (`pvbench bench train`) and a few hundred steps
#      of pvnet on rendered 640x480 images;
#   3. voting on CUDA against voting on the CPU (same field, same seed);
#   4. inference FPS at 480x640 (network + voting + PnP), fp32 and bf16 autocast.
# Without CUDA it runs what a CPU can (1, and 3 on the CPU alone) and says which GPU parts it skipped.
#
#   bash scripts/device_check.sh                 # results in $OUT (default workspace/device-check)
#   DEVICE_CHECK_QUICK=1 bash scripts/device_check.sh   # the smallest sizes (what the test runs)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY="$VENV/bin/python"
PV="$VENV/bin/pvbench"
OUT=${OUT:-workspace/device-check}
QUICK=${DEVICE_CHECK_QUICK:-0}
STEPS=${DEVICE_CHECK_STEPS:-300}
mkdir -p "$OUT"
export PVBENCH_WORKSPACE="$OUT/ws"
REPORT="$OUT/report.md"
start=$(date +%s)
stamp() { echo "== $(date -u +%T) ($(( $(date +%s) - start )) s) $*"; }

CUDA=$("$PY" -c "import torch; print(int(torch.cuda.is_available()))")
CARD=$("$PY" -c "import torch; print(torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'none (CPU only)')")
{
  echo "# pvbench device check"
  echo
  echo "- date: $(date -u +%F' '%T) UTC; pvbench $("$PY" -c 'import pvbench; print(pvbench.__version__)'); torch $("$PY" -c 'import torch; print(torch.__version__)')"
  echo "- GPU: $CARD"
  echo "- CPU: $(nproc) cores"
} > "$REPORT"

if [ "$QUICK" = 1 ]; then COUNT=4; SIZE=320x240; else COUNT=64; SIZE=640x480; fi

stamp "1. EGL rendering ($COUNT images, $SIZE)"
DATA="$PVBENCH_WORKSPACE/datasets/device-check"
t0=$(date +%s.%N)
"$PV" render --objects duck --occlusion 0:0.4 --split train --count "$COUNT" --size "$SIZE" --backend egl \
  --out "$DATA" --no-check --overwrite > "$OUT/render.log" 2>&1
t1=$(date +%s.%N)
"$PY" - "$DATA" "$t0" "$t1" "$COUNT" >> "$REPORT" <<'EOF'
import json, sys
from pathlib import Path
m = json.loads((Path(sys.argv[1]) / "pvbench_manifest.json").read_text())["renderer"]
dt = float(sys.argv[3]) - float(sys.argv[2])
nvidia = "nvidia" in (m.get("gl_vendor", "") + m.get("gl_renderer", "")).lower()
print(f"\n## 1. EGL rendering\n\n- GL vendor / renderer: {m.get('gl_vendor')} / {m.get('gl_renderer')} "
      f"({'the NVIDIA driver' if nvidia else 'not the NVIDIA driver'})")
print(f"- {sys.argv[4]} labelled images in {dt:.1f} s end to end ({int(sys.argv[4]) / dt:.1f} images/s, one worker, "
      "start-up included)")
EOF

if [ "$CUDA" = 1 ]; then
  stamp "2a. pvbench bench train on CUDA (paper profile)"
  "$PV" bench train --device cuda --profiles paper --no-data --json "$OUT/bench_train.json" > "$OUT/bench_train.txt" 2>&1 || true
  { echo; echo "## 2. The paper profile on $CARD"; echo; echo '```'; cat "$OUT/bench_train.txt"; echo '```'; } >> "$REPORT"
  stamp "2b. $STEPS steps of pvnet, paper profile, on the rendered images"
  "$PV" train --variant pvnet --objects duck --profile paper --data "$DATA" --steps "$STEPS" --device cuda \
    --no-progress --overwrite --out "$PVBENCH_WORKSPACE/models/pvnet-duck-paper" > "$OUT/train.txt" 2>&1 || true
  { echo; echo '```'; tail -n 12 "$OUT/train.txt"; echo '```'; } >> "$REPORT"
else
  stamp "2. skipped: no CUDA device (paper-profile training is a GPU part)"
  printf '\n## 2. The paper profile\n\nskipped: no CUDA device.\n' >> "$REPORT"
fi

stamp "3-4. voting on CUDA vs the CPU; inference FPS at 480x640"
"$PY" - "$CUDA" "$QUICK" >> "$REPORT" <<'EOF'
import math, sys, time
import numpy as np
import torch
from pvbench.pvnet.voting import VotingConfig, vote_keypoints

cuda, quick = sys.argv[1] == "1", sys.argv[2] == "1"
H, W = (120, 160) if quick else (480, 640)
rng = np.random.default_rng(0)
ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
mask = ((xs - W / 2) / (W / 5)) ** 2 + ((ys - H / 2) / (H / 5)) ** 2 < 1
kps = np.stack([rng.uniform(0.2 * W, 0.8 * W, 9), rng.uniform(0.2 * H, 0.8 * H, 9)], 1)
vertex = np.zeros((18, H, W), np.float32)
for k, (kx, ky) in enumerate(kps):
    ang = np.arctan2(ky - ys, kx - xs) + np.deg2rad(5) * rng.standard_normal((H, W))
    vertex[2 * k], vertex[2 * k + 1] = np.cos(ang) * mask, np.sin(ang) * mask
m, v = torch.from_numpy(mask), torch.from_numpy(vertex)

def vote(device):
    torch.cuda.synchronize() if device == "cuda" else None
    t0 = time.perf_counter()
    out = vote_keypoints(m.to(device), v.to(device), None, VotingConfig(), torch.Generator().manual_seed(0))
    torch.cuda.synchronize() if device == "cuda" else None
    return out.mean.double().cpu().numpy(), 1000 * (time.perf_counter() - t0)

cpu_kp, _ = vote("cpu")
cpu_ms = sorted(vote("cpu")[1] for _ in range(3))[1]
print(f"\n## 3. Voting ({int(mask.sum())}-pixel mask, 9 keypoints, 5 degrees of noise)\n")
print(f"- CPU: {cpu_ms:.1f} ms (median of 3), {np.abs(cpu_kp - kps).max():.3f} px from the true keypoints (max)")
if cuda:
    vote("cuda")
    gpu_kp, _ = vote("cuda")
    gpu_ms = sorted(vote("cuda")[1] for _ in range(3))[1]
    print(f"- CUDA: {gpu_ms:.1f} ms; max |CUDA - CPU| = {np.abs(gpu_kp - cpu_kp).max():.2e} px")
else:
    print("- CUDA: skipped (no CUDA device)")

print("\n## 4. Inference at 480x640 (full-width network + voting + PnP, batch 1, medians of 20)\n")
if not cuda:
    print("skipped: no CUDA device (`pvbench bench train` gives the CPU forward latency)")
    sys.exit(0)
from pvbench.geometry.camera import LINEMOD_CAMERA
from pvbench.pvnet.pnp import solve_pnp
from pvbench.pvnet.registry import VARIANTS, create_model
from pvbench.dataset.models import open_models

kp3 = open_models().keypoints(9, 8)
x = torch.randn(1, 3, 480, 640, device="cuda")
mc, vc = m.cuda(), v.cuda()
print("| variant | precision | network ms | voting + PnP ms | FPS |")
print("|---|---|---|---|---|")
for name in VARIANTS.names():
    net = create_model(name, width=1.0, num_keypoints=9).cuda().eval()
    for prec in ("fp32", "bf16"):
        with torch.inference_mode(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=prec == "bf16"):
            for _ in range(3):
                net(x)
            torch.cuda.synchronize()
            times, post = [], []
            for _ in range(20):
                t0 = time.perf_counter()
                out = net(x)
                torch.cuda.synchronize()
                t1 = time.perf_counter()
                # an untrained network's mask is noise: vote on the synthetic field of part 3 (a
                # realistic object), so the time is the time a trained model's outputs take
                votes = vote_keypoints(mc, vc, None, VotingConfig(), torch.Generator().manual_seed(0))
                solve_pnp(kp3, votes.mean.double().cpu().numpy(), LINEMOD_CAMERA.K, cov=votes.cov.double().cpu().numpy())
                torch.cuda.synchronize()
                t2 = time.perf_counter()
                times.append(1000 * (t1 - t0)); post.append(1000 * (t2 - t1))
        a, b = float(np.median(times)), float(np.median(post))
        print(f"| {name} | {prec} | {a:.1f} | {b:.1f} | {1000 / (a + b):.1f} |")
EOF
stamp "done"
echo "- total: $(( $(date +%s) - start )) s" >> "$REPORT"
cat "$REPORT"

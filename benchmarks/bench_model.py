"""Model training throughput and peak memory; the cost of the exchange and of P.

    python benchmarks/bench_model.py [--image 256] [--steps 7] [--threads 2] [--device cpu|cuda] [--amp bf16]

Each configuration runs in its own process (so the peak memory is its own): random uint8
images of the given size moved with ``hodata.stream.to_device``, synthetic targets, the
synthetic MANO-shaped asset (the MANO layer's cost does not depend on the values), Adam, two
warm-up steps, then ``--steps`` timed steps. Every step's wall time and (on CPU) process CPU
time are recorded and the **median** is reported, so a busy shared machine moves the figures
little; CPU time is the steadier of the two there. Ratios are against the no-exchange baseline
at the same batch size, measured in the same run. On ``--device cuda`` the default rows are
batch 32: baseline and P = 2, each in fp32 and bf16 autocast, with peak GPU memory.
The last line of output is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys

CHILD = r"""
import json, resource, statistics, sys, time, warnings, tempfile
warnings.filterwarnings("ignore")
import torch
bs, P, size, steps, threads, device, amp, exchange = sys.argv[1:9]
bs, P, size, steps, threads = int(bs), int(P), int(size), int(steps), int(threads)
torch.set_num_threads(threads)
from hodata import mano
from hodata.synthetic import mano_synth
from hodata.stream import to_device
from hodata.model.config import ModelConfig
from hodata.model.losses import total_loss
from hodata.model.network import CollaborativeNet
d = tempfile.mkdtemp()
mano_synth.write_synthetic_mano(d)
M = mano.load_mano(d + "/MANO_RIGHT.pkl", use_cache=False)
cfg = ModelConfig(iterations=max(P, 0), exchange=exchange if P > 0 else "none", image_size=size)
torch.manual_seed(0)
dev = torch.device(device)
net = CollaborativeNet(M, cfg).to(dev).train()
opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], 1e-4)
g = torch.Generator().manual_seed(0)
batch = {"image": torch.randint(0, 256, (bs, 3, size, size), generator=g, dtype=torch.uint8),
         "joints3d_rel": torch.randn(bs, 21, 3, generator=g) * 0.05,
         "hand_verts": torch.randn(bs, 778, 3, generator=g) * 0.05, "root3d": torch.zeros(bs, 3),
         "obj_points": torch.randn(bs, 600, 3, generator=g) * 0.05, "has_hand3d": torch.ones(bs),
         "has_hand_verts": torch.ones(bs), "has_root3d": torch.ones(bs), "has_obj_points": torch.ones(bs)}
if dev.type == "cuda":
    batch = {k: v.pin_memory() for k, v in batch.items()}
dtype = {"none": None, "bf16": torch.bfloat16, "fp16": torch.float16}[amp]
def step():
    b = to_device(batch, dev)
    with torch.autocast(dev.type, dtype=dtype, enabled=dtype is not None):
        out = net(b["image"])
    loss, _ = total_loss(out, b, cfg)
    opt.zero_grad(set_to_none=True); loss.backward(); opt.step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
for _ in range(2):
    step()
if dev.type == "cuda":
    torch.cuda.reset_peak_memory_stats()
wall, cpu = [], []
for _ in range(steps):
    t, c = time.perf_counter(), time.process_time()
    step()
    wall.append(time.perf_counter() - t); cpu.append(time.process_time() - c)
w = statistics.median(wall)
r = {"batch": bs, "P": P, "exchange": cfg.exchange_kind(), "amp": amp, "device": device,
     "s_per_step": w, "cpu_s_per_step": statistics.median(cpu), "samples_per_s": bs / w,
     "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
     "params_m": sum(p.numel() for p in net.parameters()) / 1e6}
if dev.type == "cuda":
    r["peak_gpu_mb"] = torch.cuda.max_memory_allocated() / 2 ** 20
    r["gpu"] = torch.cuda.get_device_name()
print(json.dumps(r))
"""


def measure(bs, P, a, amp="none"):
    out = subprocess.run([sys.executable, "-c", CHILD, str(bs), str(P), str(a.image), str(a.steps), str(a.threads),
                          a.device, amp, a.exchange], capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--image", type=int, default=256)
    ap.add_argument("--steps", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--exchange", default="agcn", help="the exchange of the P > 0 rows (agcn, gcn, spiral, naive)")
    ap.add_argument("--rows", default=None, help="batch:P[:amp],... (default: CPU 4:0,4:1,4:2,4:3,2:0,2:2,8:0,8:2; "
                                                 "cuda 32:0,32:2,32:0:bf16,32:2:bf16)")
    a = ap.parse_args()
    default = "32:0,32:2,32:0:bf16,32:2:bf16" if a.device.startswith("cuda") else "4:0,4:1,4:2,4:3,2:0,2:2,8:0,8:2"
    rows = []
    for spec in (a.rows or default).split(","):
        parts = spec.split(":")
        rows.append((int(parts[0]), int(parts[1]), parts[2] if len(parts) > 2 else "none"))
    print(f"image {a.image}x{a.image}, median of {a.steps} timed steps, {a.threads} threads, {a.device} "
          f"({platform.processor() or platform.machine()})")
    print(f"{'config':<24}{'batch':>6}{'amp':>6}{'s/step':>9}{'cpu s':>8}{'samples/s':>11}{'vs baseline':>13}"
          f"{'peak MB':>10}{'params M':>10}")
    results, by_key = [], {}
    for bs, P, amp in rows:
        r = measure(bs, P, a, amp)
        by_key[(bs, P, amp)] = r
        base = by_key.get((bs, 0, amp))
        r["vs_baseline"] = r["s_per_step"] / base["s_per_step"] if base else None
        results.append(r)
        name = "baseline (no exchange)" if P == 0 else f"{r['exchange']}, P = {P}"
        ratio = f"{r['vs_baseline']:.2f}x" if r["vs_baseline"] else "-"
        peak = r.get("peak_gpu_mb", r["peak_rss_mb"])
        print(f"{name:<24}{bs:>6}{amp:>6}{r['s_per_step']:>9.3f}{r['cpu_s_per_step']:>8.2f}{r['samples_per_s']:>11.2f}"
              f"{ratio:>13}{peak:>10.0f}{r['params_m']:>10.1f}")
    print(json.dumps({"benchmark": "model", "image": a.image, "steps": a.steps, "threads": a.threads,
                      "device": a.device, "rows": results}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

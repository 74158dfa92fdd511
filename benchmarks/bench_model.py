"""Model training throughput and peak memory on CPU; cost of the graph convolution and of P.

    python benchmarks/bench_model.py [--image 256] [--steps 3] [--threads 2]

Each configuration runs in its own process (so the peak resident memory is its own): random
images of the given size, synthetic targets, the synthetic MANO-shaped asset (the MANO layer's
cost does not depend on the values), Adam, one warm-up step, then ``--steps`` timed steps.
Rows: the plain two-branch baseline (no exchange), P = 1, 2, 3 at batch 4, and batch sizes
2, 4, 8 at P = 2. Ratios are against the baseline at the same batch size, in the same run.

On a GPU the absolute figures change completely (ResNet-18 and the dense 778x778 / 642x642
attention run orders of magnitude faster; memory is then GPU memory, dominated by the attention
tensors: K x N^2 per sample per branch) and the relative cost of the graph convolution grows
with batch size because attention memory is O(B N^2).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time, warnings, tempfile
warnings.filterwarnings("ignore")
import torch
torch.set_num_threads(int(sys.argv[5]))
from hodata import mano
from hodata.fixtures import mano_synth
from model.config import ModelConfig
from model.losses import total_loss
from model.network import CollaborativeNet
d = tempfile.mkdtemp()
mano_synth.write_synthetic_mano(d)
M = mano.load_mano(d + "/MANO_RIGHT.pkl", use_cache=False)
bs, P, size, steps = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
cfg = ModelConfig(iterations=max(P, 0), use_agcn=P > 0, image_size=size)
torch.manual_seed(0)
net = CollaborativeNet(M, cfg)
opt = torch.optim.Adam(net.parameters(), 1e-4)
g = torch.Generator().manual_seed(0)
batch = {"image": torch.randn(bs, 3, size, size, generator=g), "joints3d_rel": torch.randn(bs, 21, 3, generator=g) * 0.05,
         "hand_verts": torch.randn(bs, 778, 3, generator=g) * 0.05, "root3d": torch.zeros(bs, 3),
         "obj_points": torch.randn(bs, 600, 3, generator=g) * 0.05, "has_hand3d": torch.ones(bs),
         "has_hand_verts": torch.ones(bs), "has_root3d": torch.ones(bs), "has_obj_points": torch.ones(bs)}
def step():
    loss, _ = total_loss(net(batch["image"]), batch, cfg)
    opt.zero_grad(); loss.backward(); opt.step()
step()
t = time.perf_counter()
for _ in range(steps):
    step()
dt = (time.perf_counter() - t) / steps
print(json.dumps({"batch": bs, "P": P, "s_per_step": dt, "samples_per_s": bs / dt,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "params_m": sum(p.numel() for p in net.parameters()) / 1e6}))
"""


def measure(bs, P, size, steps, threads):
    out = subprocess.run([sys.executable, "-c", CHILD, str(bs), str(P), str(size), str(steps), str(threads)],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--image", type=int, default=256)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    rows = {}
    print(f"image {a.image}x{a.image}, {a.steps} timed steps, {a.threads} threads, CPU")
    print(f"{'config':<22}{'batch':>6}{'s/step':>9}{'samples/s':>11}{'vs baseline':>13}{'peak RSS MB':>13}{'params M':>10}")
    for bs, P in [(4, 0), (4, 1), (4, 2), (4, 3), (2, 0), (2, 2), (8, 0), (8, 2)]:
        r = measure(bs, P, a.image, a.steps, a.threads)
        rows[(bs, P)] = r
        base = rows.get((bs, 0))
        ratio = f"{r['s_per_step'] / base['s_per_step']:.2f}x" if base else "-"
        name = "baseline (no exchange)" if P == 0 else f"AGCN, P = {P}"
        print(f"{name:<22}{bs:>6}{r['s_per_step']:>9.2f}{r['samples_per_s']:>11.2f}{ratio:>13}"
              f"{r['peak_rss_mb']:>13.0f}{r['params_m']:>10.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

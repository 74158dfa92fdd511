# The learnability recipe: a small CPU configuration of the shipped model, trained by
# benchmarks/bench_learn.py on generated ObMan (1,200 samples) to show that the model learns
# from pixels. A hodata.model.train config; bench_learn.py sets out, train, eval and seed.
# What differs from the paper's configuration, and why:
# * 64 px crops and batch 16: a 2-core CPU does ~1.2 step/s (no exchange) to ~0.7 step/s (P = 2);
# * global_rotation: 6d: a continuous rotation for the hand's global orientation (axis-angle
#   wraps at pi; from random encoders it learns markedly slower in a few hundred steps);
# * augment: false: 600 steps are too few for augmentation to pay off;
# * random encoders (no ImageNet weights on a machine without network);
# * Adam 3e-4 for 6 epochs (450 steps of the 1,200 samples), then 3e-5 to the end — the paper's
#   drop of the rate by 10x for its last stage, early: measured without exchange, seed 0, 400
#   steps, held-out seen categories: 1e-4 throughout 51.4 mm (at 300 steps), 1e-3 -> 1e-4 46.0 mm,
#   3e-4 -> 3e-5 42.9 mm;
# * 600 steps: one run takes about 14 minutes on the 2 cores (on the generator before 2026-12-25,
#   400 steps reached 0.53x the mean predictor's hand error, 600 steps 0.48x, the mean of 3 seeds:
#   the 0.5x target; on the current one, whose hands grasp their objects, 600 steps reach 0.42x
#   on seen and 0.38x on unseen categories, 5 seeds; model/README.md).
name: learnability
out: runs/learnability
seed: 0
mano_dir: synthetic        # the synthetic MANO-shaped asset the generated ObMan hands are made of
train: []
eval: []
model: {object_classes: 3, global_rotation: 6d}  # the training split has 3 categories
loader: {batch_size: 16, num_workers: 1, crop_size: 64, shuffle_buffer: 400, augment: false}
stages:
  - {epochs: 6, lr: 3.0e-4, freeze_encoders: false}
  - {epochs: 1000, lr: 3.0e-5, freeze_encoders: false}
max_steps: 600
log_every: 20

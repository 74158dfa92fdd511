# Fine-tuning from the ObMan checkpoint (hodata.model.train config); recipes set init_from/train/eval/out
# and object_classes (20 DexYCB objects, 10 HO-3D, 4 FHB, 3 FHB⁻).
name: finetune
out: runs/finetune
seed: 0
mano_dir: null
init_from: runs/obman-pretrain/final.pt
train: [/data/hodata/dexycb-minus-train]
eval: [/data/hodata/dexycb-minus-test]
model: {object_classes: 20}
loader: {batch_size: 32, num_workers: 8, crop_size: 256, shuffle_buffer: 2000}
stages:
  - {epochs: 400, lr: 1.0e-4, freeze_encoders: false}
  - {epochs: 100, lr: 1.0e-5, freeze_encoders: true}
eval_every: 10
checkpoint_every: 1000
log_every: 20
grad_clip: 100.0
warmup_steps: 500
freeze_batchnorm: false
amp: null
channels_last: false

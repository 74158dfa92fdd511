# ObMan pretraining (hodata.model.train config). The pipeline recipes set out/train/eval with --set.
name: obman-pretrain
out: runs/obman-pretrain
seed: 0
mano_dir: null              # null = $HODATA_MANO_DIR (the user's MANO_RIGHT.pkl); never shipped
backbone_weights: null      # path of torchvision's resnet18-f37072fd.pth (ImageNet); recipes pass ${RESNET18}
require_backbone_weights: true  # real data: refuse to start from random encoders
freeze_batchnorm: false     # true = every BatchNorm in eval mode throughout (obman_train's --freeze_batchnorm)
train: [/data/hodata/obman-train]
eval: [/data/hodata/obman-test]
model: {object_classes: 8}  # O of the associative loss: ObMan's object categories
loader: {batch_size: 32, num_workers: 8, crop_size: 256, shuffle_buffer: 2000}
# The paper's schedule: Adam 1e-4 for 400 epochs, then encoders frozen and 1e-5 for 100.
stages:
  - {epochs: 400, lr: 1.0e-4, freeze_encoders: false}
  - {epochs: 100, lr: 1.0e-5, freeze_encoders: true}
eval_every: 10
checkpoint_every: 1000
log_every: 20               # loss values are read back from the GPU only at logging steps
grad_clip: 100.0            # global gradient-norm clip (mm² losses): a safety net against a bad batch
warmup_steps: 500           # linear learning-rate warm-up at the start of each run
amp: null                   # bf16 = bfloat16 autocast on GPUs that have it
channels_last: false

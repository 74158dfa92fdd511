# ObMan pretraining (model.train config). The pipeline recipes set out/train/eval with --set.
name: obman-pretrain
out: runs/obman-pretrain
seed: 0
mano_dir: null              # null = $HODATA_MANO_DIR (the user's MANO_RIGHT.pkl); never shipped
backbone_weights: null      # path of torchvision's resnet18-f37072fd.pth (ImageNet); null = random init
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

# Real data: ObMan pretraining, fine-tuning on HO-3D v3, predictions for the v3 challenge
# (pred.json, CodaLab competition 4393) on the official v3 evaluation split. v2 and v3 outputs are
# kept apart (the loader and `hodata eval ho3d` refuse to mix them).
name: ho3d_v3
vars: {WORKERS: "8"}
paths: {RESNET18: "", HO3D: /data/HO3D_v3, YCB_MODELS: /data/HO3D_v3/models, OBMAN: /data/obman, SHAPENET: /data/ShapeNetCore.v2, OUT: /data/hodata}
stages:
  - name: convert obman train
    hodata: [convert, --dataset, obman, --root, "${OBMAN}", --shapenet-root, "${SHAPENET}", --split, train, --out, "${OUT}/obman-train", --workers, "${WORKERS}"]
    done_when: ["${OUT}/obman-train/manifest.json"]
  - name: convert ho3d v3 train
    hodata: [convert, --dataset, ho3d, --version, v3, --root, "${HO3D}", --ycb-models, "${YCB_MODELS}", --split, train, --out, "${OUT}/ho3d-v3-train", --workers, "${WORKERS}"]
    done_when: ["${OUT}/ho3d-v3-train/manifest.json"]
  - name: convert ho3d v3 evaluation
    hodata: [convert, --dataset, ho3d, --version, v3, --root, "${HO3D}", --ycb-models, "${YCB_MODELS}", --split, evaluation, --out, "${OUT}/ho3d-v3-evaluation", --workers, "${WORKERS}"]
    done_when: ["${OUT}/ho3d-v3-evaluation/manifest.json"]
  - name: pretrain on obman
    python: [-m, hodata.model.train, --config, "${HERE}/train_obman.yaml", --set, "backbone_weights=${RESNET18}", --set, "out=${OUT}/runs/obman-pretrain", --set, "train=[${OUT}/obman-train]", --set, "eval=[]"]
    done_when: ["${OUT}/runs/obman-pretrain/final.pt"]
  - name: fine-tune on ho3d v3
    python: [-m, hodata.model.train, --config, "${HERE}/train_finetune.yaml", --set, "out=${OUT}/runs/ho3d-v3",
             --set, "init_from=${OUT}/runs/obman-pretrain/final.pt", --set, "train=[${OUT}/ho3d-v3-train]", --set, "eval=[]",
             --set, "model={object_classes: 10, mano_tips: ho3d_v3}"]
    done_when: ["${OUT}/runs/ho3d-v3/final.pt"]
  - name: predict the v3 evaluation split (writes pred.json)
    python: [-m, hodata.model.evaluate, --checkpoint, "${OUT}/runs/ho3d-v3/final.pt", --data, "${OUT}/ho3d-v3-evaluation", --out, "${OUT}/eval/ho3d-v3"]
    done_when: ["${OUT}/eval/ho3d-v3/pred.json"]

# Real data: ObMan pretraining (see dexycb_minus.yaml for its stages), fine-tuning on HO-3D v2,
# predictions for the challenge (pred.json) on the official evaluation split.
name: ho3d
vars: {WORKERS: "8"}
paths: {RESNET18: "", HO3D: /data/HO3D_v2, YCB_MODELS: /data/HO3D_v2/models, OBMAN: /data/obman, SHAPENET: /data/ShapeNetCore.v2, OUT: /data/hodata}
stages:
  - name: convert obman train
    hodata: [convert, --dataset, obman, --root, "${OBMAN}", --shapenet-root, "${SHAPENET}", --split, train, --out, "${OUT}/obman-train", --workers, "${WORKERS}"]
    done_when: ["${OUT}/obman-train/manifest.json"]
  - name: convert ho3d train
    hodata: [convert, --dataset, ho3d, --root, "${HO3D}", --ycb-models, "${YCB_MODELS}", --split, train, --out, "${OUT}/ho3d-train", --workers, "${WORKERS}"]
    done_when: ["${OUT}/ho3d-train/manifest.json"]
  - name: convert ho3d evaluation
    hodata: [convert, --dataset, ho3d, --root, "${HO3D}", --ycb-models, "${YCB_MODELS}", --split, evaluation, --out, "${OUT}/ho3d-evaluation", --workers, "${WORKERS}"]
    done_when: ["${OUT}/ho3d-evaluation/manifest.json"]
  - name: pretrain on obman
    python: [-m, hodata.model.train, --config, "${HERE}/train_obman.yaml", --set, "backbone_weights=${RESNET18}", --set, "out=${OUT}/runs/obman-pretrain", --set, "train=[${OUT}/obman-train]", --set, "eval=[]"]
    done_when: ["${OUT}/runs/obman-pretrain/final.pt"]
  - name: fine-tune on ho3d
    python: [-m, hodata.model.train, --config, "${HERE}/train_finetune.yaml", --set, "out=${OUT}/runs/ho3d",
             --set, "init_from=${OUT}/runs/obman-pretrain/final.pt", --set, "train=[${OUT}/ho3d-train]", --set, "eval=[]",
             --set, "model={object_classes: 10, mano_tips: ho3d_v2}"]
    done_when: ["${OUT}/runs/ho3d/final.pt"]
  - name: predict the evaluation split (writes pred.json)
    python: [-m, hodata.model.evaluate, --checkpoint, "${OUT}/runs/ho3d/final.pt", --data, "${OUT}/ho3d-evaluation", --out, "${OUT}/eval/ho3d"]
    done_when: ["${OUT}/eval/ho3d/pred.json"]

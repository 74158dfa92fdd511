# Real data: ObMan pretraining, fine-tuning and evaluation on FHB (action presets).
name: fhb_action
vars: {WORKERS: "8"}
paths: {RESNET18: "", FHB: /data/FHB, OBMAN: /data/obman, SHAPENET: /data/ShapeNetCore.v2, OUT: /data/hodata}
stages:
  - name: convert obman train
    hodata: [convert, --dataset, obman, --root, "${OBMAN}", --shapenet-root, "${SHAPENET}", --split, train, --out, "${OUT}/obman-train", --workers, "${WORKERS}"]
    done_when: ["${OUT}/obman-train/manifest.json"]
  - name: convert fhb action-train
    hodata: [convert, --dataset, fhb, --root, "${FHB}", --split, action-train, --out, "${OUT}/fhb-action-train", --max-side, "480", --workers, "${WORKERS}"]
    done_when: ["${OUT}/fhb-action-train/manifest.json"]
  - name: convert fhb action-test
    hodata: [convert, --dataset, fhb, --root, "${FHB}", --split, action-test, --out, "${OUT}/fhb-action-test", --max-side, "480", --workers, "${WORKERS}"]
    done_when: ["${OUT}/fhb-action-test/manifest.json"]
  - name: pretrain on obman
    python: [-m, hodata.model.train, --config, "${HERE}/train_obman.yaml", --set, "backbone_weights=${RESNET18}", --set, "out=${OUT}/runs/obman-pretrain", --set, "train=[${OUT}/obman-train]", --set, "eval=[]"]
    done_when: ["${OUT}/runs/obman-pretrain/final.pt"]
  - name: fine-tune on fhb action
    python: [-m, hodata.model.train, --config, "${HERE}/train_finetune.yaml", --set, "out=${OUT}/runs/fhb-action",
             --set, "init_from=${OUT}/runs/obman-pretrain/final.pt", --set, "train=[${OUT}/fhb-action-train]",
             --set, "eval=[${OUT}/fhb-action-test]", --set, "model={object_classes: 4}"]
    done_when: ["${OUT}/runs/fhb-action/final.pt"]
  - name: evaluate
    python: [-m, hodata.model.evaluate, --checkpoint, "${OUT}/runs/fhb-action/final.pt", --data, "${OUT}/fhb-action-test", --out, "${OUT}/eval/fhb-action", --contact]
    done_when: ["${OUT}/eval/fhb-action/scores.json"]

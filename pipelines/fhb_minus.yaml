# Real data: ObMan pretraining, fine-tuning and evaluation on FHB (minus presets).
name: fhb_minus
vars: {WORKERS: "8"}
paths: {RESNET18: "", FHB: /data/FHB, OBMAN: /data/obman, SHAPENET: /data/ShapeNetCore.v2, OUT: /data/hodata}
stages:
  - name: convert obman train
    hodata: [convert, --dataset, obman, --root, "${OBMAN}", --shapenet-root, "${SHAPENET}", --split, train, --out, "${OUT}/obman-train", --workers, "${WORKERS}"]
    done_when: ["${OUT}/obman-train/manifest.json"]
  - name: convert fhb minus-train
    hodata: [convert, --dataset, fhb, --root, "${FHB}", --split, minus-train, --out, "${OUT}/fhb-minus-train", --max-side, "480", --workers, "${WORKERS}"]
    done_when: ["${OUT}/fhb-minus-train/manifest.json"]
  - name: convert fhb minus-test
    hodata: [convert, --dataset, fhb, --root, "${FHB}", --split, minus-test, --out, "${OUT}/fhb-minus-test", --max-side, "480", --workers, "${WORKERS}"]
    done_when: ["${OUT}/fhb-minus-test/manifest.json"]
  - name: pretrain on obman
    python: [-m, hodata.model.train, --config, "${HERE}/train_obman.yaml", --set, "backbone_weights=${RESNET18}", --set, "out=${OUT}/runs/obman-pretrain", --set, "train=[${OUT}/obman-train]", --set, "eval=[]"]
    done_when: ["${OUT}/runs/obman-pretrain/final.pt"]
  - name: fine-tune on fhb minus
    python: [-m, hodata.model.train, --config, "${HERE}/train_finetune.yaml", --set, "out=${OUT}/runs/fhb-minus",
             --set, "init_from=${OUT}/runs/obman-pretrain/final.pt", --set, "train=[${OUT}/fhb-minus-train]",
             --set, "eval=[${OUT}/fhb-minus-test]", --set, "model={object_classes: 3}"]
    done_when: ["${OUT}/runs/fhb-minus/final.pt"]
  - name: evaluate
    python: [-m, hodata.model.evaluate, --checkpoint, "${OUT}/runs/fhb-minus/final.pt", --data, "${OUT}/fhb-minus-test", --out, "${OUT}/eval/fhb-minus", --contact]
    done_when: ["${OUT}/eval/fhb-minus/scores.json"]

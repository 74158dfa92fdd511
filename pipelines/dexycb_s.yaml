# Real data: ObMan pretraining, fine-tuning and evaluation on an official DexYCB setup S0–S3
# (--set SETUP=s1 for unseen subjects, ...). Writes the toolkit's result file and scores it.
name: dexycb-setup
vars: {SETUP: s0, WORKERS: "8"}
paths: {RESNET18: "", DEXYCB: /data/DexYCB, OBMAN: /data/obman, SHAPENET: /data/ShapeNetCore.v2, OUT: /data/hodata}
stages:
  - name: convert obman train
    hodata: [convert, --dataset, obman, --root, "${OBMAN}", --shapenet-root, "${SHAPENET}", --split, train, --out, "${OUT}/obman-train", --workers, "${WORKERS}"]
    done_when: ["${OUT}/obman-train/manifest.json"]
  - name: convert dexycb train
    hodata: [convert, --dataset, dexycb, --root, "${DEXYCB}", --split, "${SETUP}-train", --out, "${OUT}/dexycb-${SETUP}-train", --workers, "${WORKERS}"]
    done_when: ["${OUT}/dexycb-${SETUP}-train/manifest.json"]
  - name: convert dexycb test
    hodata: [convert, --dataset, dexycb, --root, "${DEXYCB}", --split, "${SETUP}-test", --out, "${OUT}/dexycb-${SETUP}-test", --workers, "${WORKERS}"]
    done_when: ["${OUT}/dexycb-${SETUP}-test/manifest.json"]
  - name: pretrain on obman
    python: [-m, hodata.model.train, --config, "${HERE}/train_obman.yaml", --set, "backbone_weights=${RESNET18}", --set, "out=${OUT}/runs/obman-pretrain", --set, "train=[${OUT}/obman-train]", --set, "eval=[]"]
    done_when: ["${OUT}/runs/obman-pretrain/final.pt"]
  - name: fine-tune on dexycb
    python: [-m, hodata.model.train, --config, "${HERE}/train_finetune.yaml", --set, "out=${OUT}/runs/dexycb-${SETUP}",
             --set, "init_from=${OUT}/runs/obman-pretrain/final.pt", --set, "train=[${OUT}/dexycb-${SETUP}-train]",
             --set, "eval=[]", --set, "model={object_classes: 20}"]
    done_when: ["${OUT}/runs/dexycb-${SETUP}/final.pt"]
  - name: predict the test split
    python: [-m, hodata.model.evaluate, --checkpoint, "${OUT}/runs/dexycb-${SETUP}/final.pt", --data, "${OUT}/dexycb-${SETUP}-test", --out, "${OUT}/eval/dexycb-${SETUP}"]
    done_when: ["${OUT}/eval/dexycb-${SETUP}/dexycb_results.txt"]
  - name: toolkit hand-pose scores
    hodata: [eval, dexycb, --results, "${OUT}/eval/dexycb-${SETUP}/dexycb_results.txt", --split-dir, "${OUT}/dexycb-${SETUP}-test", --out, "${OUT}/eval/dexycb-${SETUP}"]
    done_when: ["${OUT}/eval/dexycb-${SETUP}/dexycb_hpe.json"]

# Real data: ObMan pretraining, then fine-tuning and evaluation on DexYCB⁻.
#   hodata pipeline run pipelines/dexycb_minus.yaml --set DEXYCB=/data/DexYCB --set OBMAN=/data/obman \
#       --set SHAPENET=/data/ShapeNetCore.v2 --set OUT=/data/hodata --set RESNET18=/data/resnet18-f37072fd.pth
name: dexycb-minus
vars: {WORKERS: "8"}
paths: {RESNET18: "", DEXYCB: /data/DexYCB, OBMAN: /data/obman, SHAPENET: /data/ShapeNetCore.v2, OUT: /data/hodata}
stages:
  - name: convert obman train
    hodata: [convert, --dataset, obman, --root, "${OBMAN}", --shapenet-root, "${SHAPENET}", --split, train, --out, "${OUT}/obman-train", --workers, "${WORKERS}"]
    done_when: ["${OUT}/obman-train/manifest.json"]
  - name: convert obman test
    hodata: [convert, --dataset, obman, --root, "${OBMAN}", --shapenet-root, "${SHAPENET}", --split, test, --out, "${OUT}/obman-test", --workers, "${WORKERS}"]
    done_when: ["${OUT}/obman-test/manifest.json"]
  - name: convert dexycb minus-train
    hodata: [convert, --dataset, dexycb, --root, "${DEXYCB}", --split, minus-train, --out, "${OUT}/dexycb-minus-train", --workers, "${WORKERS}"]
    done_when: ["${OUT}/dexycb-minus-train/manifest.json"]
  - name: convert dexycb minus-test
    hodata: [convert, --dataset, dexycb, --root, "${DEXYCB}", --split, minus-test, --out, "${OUT}/dexycb-minus-test", --workers, "${WORKERS}"]
    done_when: ["${OUT}/dexycb-minus-test/manifest.json"]
  - name: verify
    hodata: [verify, "${OUT}/dexycb-minus-train", "--no-decode"]
  - name: stats
    hodata: [stats, "${OUT}/obman-train", "${OUT}/dexycb-minus-train", "${OUT}/dexycb-minus-test", --out, "${OUT}/reports/dexycb-minus"]
    done_when: ["${OUT}/reports/dexycb-minus/stats.json"]
  - name: pretrain on obman
    python: [-m, hodata.model.train, --config, "${HERE}/train_obman.yaml", --set, "backbone_weights=${RESNET18}", --set, "out=${OUT}/runs/obman-pretrain",
             --set, "train=[${OUT}/obman-train]", --set, "eval=[${OUT}/obman-test]"]
    done_when: ["${OUT}/runs/obman-pretrain/final.pt"]
  - name: evaluate the pretrained model on obman test (the paper's ObMan column, with contact)
    python: [-m, hodata.model.evaluate, --checkpoint, "${OUT}/runs/obman-pretrain/final.pt", --data, "${OUT}/obman-test",
             --out, "${OUT}/eval/obman-test", --contact]
    done_when: ["${OUT}/eval/obman-test/scores.json"]
  - name: fine-tune on dexycb minus
    python: [-m, hodata.model.train, --config, "${HERE}/train_finetune.yaml", --set, "out=${OUT}/runs/dexycb-minus",
             --set, "init_from=${OUT}/runs/obman-pretrain/final.pt", --set, "train=[${OUT}/dexycb-minus-train]",
             --set, "eval=[${OUT}/dexycb-minus-test]", --set, "model={object_classes: 20}"]
    done_when: ["${OUT}/runs/dexycb-minus/final.pt"]
  - name: evaluate
    python: [-m, hodata.model.evaluate, --checkpoint, "${OUT}/runs/dexycb-minus/final.pt", --data, "${OUT}/dexycb-minus-test",
             --out, "${OUT}/eval/dexycb-minus", --contact]
    done_when: ["${OUT}/eval/dexycb-minus/scores.json"]

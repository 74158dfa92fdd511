# Real data: ObMan pretraining, then fine-tuning on OakInk-Image SP2 (unseen objects) train+val and
# the official HMR scores on its test list.
#   hodata pipeline run pipelines/oakink_sp2.yaml --set OAKINK=/data/OakInk --set OBMAN=/data/obman \
#       --set SHAPENET=/data/ShapeNetCore.v2 --set OUT=/data/hodata --set RESNET18=/data/resnet18-f37072fd.pth
# SP0 (views) or SP1 (subjects): --set SPLIT=sp0 or sp1. OakInk's 100 objects fall in 32 categories
# (the associative loss's O).
name: oakink-sp2
vars: {WORKERS: "8", SPLIT: sp2}
paths: {RESNET18: "", OAKINK: /data/OakInk, OBMAN: /data/obman, SHAPENET: /data/ShapeNetCore.v2, OUT: /data/hodata}
stages:
  - name: convert obman train
    hodata: [convert, --dataset, obman, --root, "${OBMAN}", --shapenet-root, "${SHAPENET}", --split, train, --out, "${OUT}/obman-train", --workers, "${WORKERS}"]
    done_when: ["${OUT}/obman-train/manifest.json"]
  - name: convert oakink trainval
    hodata: [convert, --dataset, oakink, --root, "${OAKINK}", --split, "${SPLIT}-trainval", --out, "${OUT}/oakink-${SPLIT}-trainval", --workers, "${WORKERS}"]
    done_when: ["${OUT}/oakink-${SPLIT}-trainval/manifest.json"]
  - name: convert oakink test
    hodata: [convert, --dataset, oakink, --root, "${OAKINK}", --split, "${SPLIT}-test", --out, "${OUT}/oakink-${SPLIT}-test", --workers, "${WORKERS}"]
    done_when: ["${OUT}/oakink-${SPLIT}-test/manifest.json"]
  - name: verify
    hodata: [verify, "${OUT}/oakink-${SPLIT}-test", "--no-decode"]
  - name: stats
    hodata: [stats, "${OUT}/oakink-${SPLIT}-trainval", "${OUT}/oakink-${SPLIT}-test", --out, "${OUT}/reports/oakink-${SPLIT}"]
    done_when: ["${OUT}/reports/oakink-${SPLIT}/stats.json"]
  - name: pretrain on obman
    python: [-m, hodata.model.train, --config, "${HERE}/train_obman.yaml", --set, "backbone_weights=${RESNET18}", --set, "out=${OUT}/runs/obman-pretrain",
             --set, "train=[${OUT}/obman-train]"]
    done_when: ["${OUT}/runs/obman-pretrain/final.pt"]
  - name: fine-tune on oakink
    python: [-m, hodata.model.train, --config, "${HERE}/train_finetune.yaml", --set, "out=${OUT}/runs/oakink-${SPLIT}",
             --set, "init_from=${OUT}/runs/obman-pretrain/final.pt", --set, "train=[${OUT}/oakink-${SPLIT}-trainval]",
             --set, "eval=[${OUT}/oakink-${SPLIT}-test]", --set, "model={object_classes: 32}"]
    done_when: ["${OUT}/runs/oakink-${SPLIT}/final.pt"]
  - name: evaluate (writes oakink_results.npz, the benchmark's input)
    python: [-m, hodata.model.evaluate, --checkpoint, "${OUT}/runs/oakink-${SPLIT}/final.pt", --data, "${OUT}/oakink-${SPLIT}-test",
             --out, "${OUT}/eval/oakink-${SPLIT}"]
    done_when: ["${OUT}/eval/oakink-${SPLIT}/scores.json"]
  - name: official scores (root-aligned MPJPE at joint 9, PA-MPJPE, MPVPE, AUC)
    hodata: [eval, oakink, --results, "${OUT}/eval/oakink-${SPLIT}/oakink_results.npz", --split-dir, "${OUT}/oakink-${SPLIT}-test",
             --out, "${OUT}/eval/oakink-${SPLIT}"]
    done_when: ["${OUT}/eval/oakink-${SPLIT}/oakink_hmr.json"]

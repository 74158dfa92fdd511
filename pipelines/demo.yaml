# The embedded default job on generated data: generate → convert → verify → browse → stats → inspect →
# pretrain (ObMan) → fine-tune (DexYCB⁻) → evaluate. Run by `hodata demo` (bash scripts/demo.sh).
name: demo
vars: {WORKERS: "2"}
paths: {OUT: ../demo_out}
stages:
  - name: generate a DexYCB tree
    hodata: [generate, dexycb, --out, "${OUT}/DexYCB", --frames, "1"]
    done_when: ["${OUT}/DexYCB/calibration"]
  - name: generate an ObMan + ShapeNet tree
    hodata: [generate, obman, --out, "${OUT}/obman-src", --frames, "8"]
    done_when: ["${OUT}/obman-src/obman/train/meta"]
  - name: convert dexycb s0-train
    hodata: [convert, --dataset, dexycb, --root, "${OUT}/DexYCB", --split, s0-train, --out, "${OUT}/s0-train", --shard-size, "200", --workers, "${WORKERS}", --with, "depth,seg", --no-progress]
    done_when: ["${OUT}/s0-train/manifest.json"]
  - name: convert dexycb minus-train
    hodata: [convert, --dataset, dexycb, --root, "${OUT}/DexYCB", --split, minus-train, --out, "${OUT}/minus-train", --shard-size, "100", --workers, "${WORKERS}", --no-progress]
    done_when: ["${OUT}/minus-train/manifest.json"]
  - name: convert dexycb minus-val
    hodata: [convert, --dataset, dexycb, --root, "${OUT}/DexYCB", --split, minus-val, --out, "${OUT}/minus-val", --shard-size, "100", --workers, "${WORKERS}", --no-progress]
    done_when: ["${OUT}/minus-val/manifest.json"]
  - name: convert obman train
    hodata: [convert, --dataset, obman, --root, "${OUT}/obman-src/obman", --shapenet-root, "${OUT}/obman-src/ShapeNetCore.v2", --split, train, --out, "${OUT}/obman-train", --shard-size, "16", --workers, "${WORKERS}", --no-progress]
    done_when: ["${OUT}/obman-train/manifest.json"]
  - name: verify
    hodata: [verify, "${OUT}/s0-train"]
  - name: verify minus-train
    hodata: [verify, "${OUT}/minus-train"]
  - name: sample browser
    hodata: [browse, "${OUT}/s0-train", "${OUT}/minus-train", --out, "${OUT}/browse", --samples, "100"]
    done_when: ["${OUT}/browse/rows.js"]
  - name: statistics report
    hodata: [stats, "${OUT}/s0-train", "${OUT}/minus-train", --out, "${OUT}/report", --browse, "${OUT}/browse"]
    done_when: ["${OUT}/report/stats.json"]
  - name: inspect picture
    hodata: [inspect, "${OUT}/s0-train", --grid, "6", --out, "${OUT}/inspect.png"]
    done_when: ["${OUT}/inspect.png"]
  - name: pretrain on obman
    python: [-m, hodata.model.train, --config, "${HERE}/demo_train.yaml", --no-progress, --set, "out=${OUT}/runs/obman",
             --set, "train=[${OUT}/obman-train]", --set, "eval=[${OUT}/obman-train]"]
    done_when: ["${OUT}/runs/obman/final.pt"]
  - name: fine-tune on dexycb minus
    python: [-m, hodata.model.train, --config, "${HERE}/demo_train.yaml", --no-progress, --set, "out=${OUT}/runs/dexycb-minus",
             --set, "init_from=${OUT}/runs/obman/final.pt", --set, "train=[${OUT}/minus-train]",
             --set, "eval=[${OUT}/minus-val]", --set, "model={node_features: 8, object_classes: 20}"]
    done_when: ["${OUT}/runs/dexycb-minus/final.pt"]
  - name: evaluate
    python: [-m, hodata.model.evaluate, --checkpoint, "${OUT}/runs/dexycb-minus/final.pt", --data, "${OUT}/minus-val",
             --out, "${OUT}/eval", --workers, "1"]
    done_when: ["${OUT}/eval/scores.json"]

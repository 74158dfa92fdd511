# One variant of the paper's ablation (FHB⁻, hand error / object error, with and without L_asso):
# ObMan pretraining, fine-tuning on FHB⁻ and evaluation, all with the variant's model options.
# Each variant is a full run of its own (its layers differ, so it cannot start from another
# variant's checkpoint). pipelines/ablations.sh runs every variant of the paper's table.
#   hodata pipeline run pipelines/ablation_fhb_minus.yaml --set VARIANT=p3 --set "MODEL={iterations: 3}" \
#       --set FHB=/data/FHB --set OBMAN=/data/obman --set SHAPENET=/data/ShapeNetCore.v2 --set OUT=/data/hodata \
#       --set RESNET18=/data/resnet18-f37072fd.pth
name: ablation-fhb-minus
vars: {VARIANT: p2, MODEL: "{}", WORKERS: "8"}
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
  - name: pretrain on obman (variant)
    python: [-m, hodata.model.train, --config, "${HERE}/train_obman.yaml", --set, "backbone_weights=${RESNET18}",
             --set, "out=${OUT}/ablation/${VARIANT}/obman-pretrain", --set, "train=[${OUT}/obman-train]", --set, "eval=[]",
             --set, "model=${MODEL}"]
    done_when: ["${OUT}/ablation/${VARIANT}/obman-pretrain/final.pt"]
  - name: fine-tune on fhb minus (variant)
    python: [-m, hodata.model.train, --config, "${HERE}/train_finetune.yaml", --set, "out=${OUT}/ablation/${VARIANT}/fhb-minus",
             --set, "init_from=${OUT}/ablation/${VARIANT}/obman-pretrain/final.pt", --set, "train=[${OUT}/fhb-minus-train]",
             --set, "eval=[]", --set, "model=${MODEL}"]
    done_when: ["${OUT}/ablation/${VARIANT}/fhb-minus/final.pt"]
  - name: evaluate (variant)
    python: [-m, hodata.model.evaluate, --checkpoint, "${OUT}/ablation/${VARIANT}/fhb-minus/final.pt", --data, "${OUT}/fhb-minus-test",
             --out, "${OUT}/ablation/${VARIANT}/eval"]
    done_when: ["${OUT}/ablation/${VARIANT}/eval/scores.json"]

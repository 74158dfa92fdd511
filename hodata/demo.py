"""The embedded default job: the ``pipelines/demo.yaml`` recipe on generated data — generate
DexYCB and ObMan trees, convert, verify, write a report and a picture, pretrain, fine-tune and
evaluate the model for a few steps — then a summary."""

from __future__ import annotations

import json
from pathlib import Path

from hodata.errors import UsageError

def _recipe() -> Path:
    """pipelines/demo.yaml: packaged as hodata/recipes in a wheel, at the top of a checkout."""
    here = Path(__file__).resolve().parent
    packaged = here / "recipes" / "demo.yaml"
    return packaged if packaged.is_file() else here.parent / "pipelines" / "demo.yaml"


RECIPE = _recipe()


def run_demo(out: Path, workers: int = 2) -> int:
    from hodata import pipeline
    from hodata.output import read_manifest

    if not RECIPE.is_file():
        raise UsageError(f"{RECIPE}: the demo recipe is not there (a broken installation: reinstall hodata)")
    out = Path(out)
    rc = pipeline.run(RECIPE, {"OUT": str(out), "WORKERS": str(workers)})
    if rc != 0:
        return rc
    for name in ("s0-train", "minus-train", "obman-train"):
        m = read_manifest(out / name)
        funnel = " -> ".join(f"{f['stage']} {f['count']}" for f in m["filters"])
        print(f"[demo] {name}: {m['counts']['written']} samples, {m['num_shards']} shards, "
              f"{m['counts']['rejected']} rejected; funnel: {funnel}")
    for run in ("obman", "dexycb-minus"):
        rows = [json.loads(x) for x in (out / "runs" / run / "log.jsonl").read_text().splitlines()]
        k = max(1, len(rows) // 5)
        # the reconstruction terms (mm²), not the weighted sum: the balanced L_asso weight moves it
        rec = [r.get("reconstruction", r["loss"]) for r in rows]
        first, last = sum(rec[:k]) / k, sum(rec[-k:]) / k
        print(f"[demo] training {run}: {len(rows)} logged steps, mean reconstruction loss of the first {k} "
              f"{first:.0f} mm² -> last {k} {last:.0f} mm² ({out}/runs/{run}/loss.png)")
    scores = json.loads((out / "eval" / "scores.json").read_text())
    shown = {k: float(f"{v:.4g}") if isinstance(v, float) else v for k, v in scores.items() if k != "hand_pck_curve"}
    print(f"[demo] evaluation on minus-val: {json.dumps(shown)}")  # rounded for people; scores.json keeps all digits
    print(f"[demo] done: report {out}/report/report.html, sample browser {out}/browse/index.html, "
          f"picture {out}/inspect.png, runs in {out}/runs")
    return 0

"""A curated mutation run: one-line changes to the critical modules, each run against the tests
that claim to guard it; prints which were caught and the score. Run by hand (not in CI):

    python scripts/mutations.py [--only NAME ...] [--list]

Every mutation is applied in a scratch copy of the committed tree (``git worktree`` at HEAD), never
in the working tree, and the tests run with that copy first on ``sys.path``. A mutation counts as
caught when its test selection fails. Add a row when you add a guarantee.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# name, file, original text, mutated text, pytest selection
MUTATIONS = [
    ("ho3d-reorder", "hodata/conventions.py", "MANO_TO_STANDARD = (0, 13, 14, 15, 16,",
     "MANO_TO_STANDARD = (0, 14, 13, 15, 16,", "tests/test_ho3d.py"),
    ("opengl-flip", "hodata/conventions.py", "OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0])",
     "OPENGL_TO_OPENCV = np.diag([1.0, 1.0, -1.0])", "tests/test_ho3d.py"),
    ("fhb-reorder", "hodata/conventions.py", "FHB_TO_STANDARD = (0, 1, 6, 7, 8,",
     "FHB_TO_STANDARD = (0, 1, 7, 6, 8,", "tests/test_fhb.py"),
    ("crop-centre", "hodata/geometry.py", "c = np.floor((b[:2] + b[2:]) / 2)",
     "c = np.ceil((b[:2] + b[2:]) / 2)", "tests/test_geometry.py tests/test_stream.py"),
    ("fingerprint-shard-size", "hodata/conversion/options.py", '"extras": sorted(opts.extras), "shard_size": opts.shard_size,',
     '"extras": sorted(opts.extras),', "tests/test_writer.py"),
    ("resume-rewrites", "hodata/conversion/run.py",
     "todo = [i for i in mine if i not in finished]",
     "todo = list(mine)", "tests/test_writer.py"),
    ("enospc-as-reject", "hodata/conversion/shards.py", "raise  # the output device is full: not this sample's fault",
     "pass", "tests/test_writer.py"),
    ("foreign-out-accepted", "hodata/conversion/ownership.py", "    if foreign:\n", "    if False:\n", "tests/test_writer.py"),
    ("member-order", "hodata/tario.py", "for field in sorted(fields):", "for field in fields:",
     "tests/test_writer.py"),
    ("contact-tie", "hodata/sources/dexycb.py", "FilterOutcome(2 if d <= thr else 1)",
     "FilterOutcome(2 if d < thr else 1)", "tests/test_dexycb_minus.py"),
    ("procrustes-scale", "hodata/metrics.py", "return (p0 @ R.T) * s * ng + mu_g", "return (p0 @ R.T) * ng + mu_g",
     "tests/test_eval.py"),
    ("ho3d-thresholds", "hodata/protocols/ho3d_challenge.py", "np.linspace(0.0, 0.05, 100)",
     "np.linspace(0.0, 0.05, 50)", "tests/test_eval.py"),
    ("object-dtype", "hodata/safe_pickle.py", 'PLAIN_DTYPE_KINDS = frozenset("biufcSU")',
     'PLAIN_DTYPE_KINDS = frozenset("biufcSUO")', "tests/test_hostile_pickles.py"),
    ("verify-duplicates", "hodata/verify.py", "    if dups:\n", "    if False:\n", "tests/test_verify.py"),
    ("loader-spins", "hodata/stream.py", "if failures[oi] >= MAX_CONSECUTIVE_BAD_SAMPLES:", "if False:",
     "tests/test_stream.py"),
    ("reduced-centre", "hodata/crops.py", "T = np.array([[r, 0.0, (r - 1) / 2], [0.0, r, (r - 1) / 2], [0.0, 0.0, 1.0]])",
     "T = np.array([[r, 0.0, 0.0], [0.0, r, 0.0], [0.0, 0.0, 1.0]])", "tests/test_stream.py"),
    ("region-offset", "hodata/crops.py", "A_region[:, 2] += A[:, :2] @ np.array([x, y], dtype=np.float64)",
     "pass", "tests/test_stream.py::test_region_decoding_gives_the_full_decodes_crop"),
    ("region-margin", "hodata/crops.py", "width: int, height: int, margin: int = 3):",
     "width: int, height: int, margin: int = 0):", "tests/test_stream.py::test_region_decoding_gives_the_full_decodes_crop"),
    ("batch-object-unmirrored", "hodata/crops.py", "obj_pts[has_obj] = (posed @ RT[has_obj]) * mirror[has_obj]",
     "obj_pts[has_obj] = posed @ RT[has_obj]", "tests/test_stream.py::test_batch_targets_equal_each_sample_alone"),
    ("batch-2d-unmirrored", "hodata/crops.py", "moved * [-1.0, 1.0] + [S - 1, 0.0], moved)", "moved, moved)",
     "tests/test_stream.py::test_batch_targets_equal_each_sample_alone"),
    ("batch-mano-unmirrored", "hodata/crops.py", "turn[:, :3, :3] = R * mirror.transpose(0, 2, 1)",
     "turn[:, :3, :3] = R", "tests/test_stream.py::test_batch_targets_equal_each_sample_alone"),
    ("meta-types-unchecked", "hodata/schema.py",
     "            if not isinstance(have.get(k), t) or isinstance(have.get(k), bool):", "            if False:",
     "tests/test_stream.py::test_hostile_samples_are_skipped_not_batched tests/test_schema.py"),
    ("lease-returned-on-arrival", "hodata/stream.py", "        weakref.finalize(view, self.give_back, lease)\n",
     "        self.give_back(lease)\n", "tests/test_stream.py::test_batch_blocks_are_reused_only_after_the_image_is_let_go"),
    ("pool-ignores-leases", "hodata/stream.py", "if lent[k] == returned[k]), None)", "if True), None)",
     "tests/test_stream.py::test_batch_blocks_are_reused_only_after_the_image_is_let_go"),
    ("evicted-block-reused", "hodata/stream.py",
     "            self._blocks[slot] = None\n        if self._blocks[slot] is None or",
     "            pass\n        if self._blocks[slot] is None or",
     "tests/test_stream.py::test_batch_blocks_are_reused_only_after_the_image_is_let_go"),
    ("evict-newest-lease", "hodata/stream.py", "slot = int(np.argmin(lent))", "slot = int(np.argmax(lent))",
     "tests/test_stream.py::test_block_pool_leases_by_hand"),
    ("lease-numbers-per-slot", "hodata/stream.py", "lent[slot] = lent.max() + 1", "lent[slot] += 1",
     "tests/test_stream.py::test_block_pool_leases_by_hand"),
    ("render-failure-ends-epoch", "hodata/stream.py",
     "                    except Exception as e:  # noqa: BLE001\n                        errors[n] = e\n                        continue",
     "                    except KeyError as e:  # noqa: BLE001\n                        errors[n] = e\n                        continue",
     "tests/test_stream.py::test_hostile_samples_are_skipped_not_batched"),
    ("multi-scan-unchecked", "hodata/images.py", "        if not multiple_scans:\n            return\n",
     "        return\n", "tests/test_images.py"),
    ("unmirror", "model/scoring.py", "x = np.where(np.asarray(flipped, bool)[:, None, None], x * MIRROR, x)",
     "x = x", "tests/test_model_exchange.py::test_an_oracle_scores_zero_in_the_dexycb_evaluator_with_both_hands"),
    ("asso-saturates", "model/losses.py", "phi = torch.nn.functional.normalize(phi, dim=1)", "phi = phi * 10",
     "tests/test_model_exchange.py::test_the_associative_loss_has_a_gradient_at_initialisation"),
]


def run(name, rel, old, new, selection) -> bool | None:
    work = Path(tempfile.mkdtemp(prefix=f"hodata-mut-{name}-"))
    tree = work / "tree"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(tree), "HEAD"], check=True)
    try:
        path = tree / rel
        text = path.read_text()
        if old not in text:
            print(f"{name}: the original text is no longer in {rel}; update the table")
            return None
        path.write_text(text.replace(old, new, 1))
        # hodata.model is the top-level model/ folder, mapped there by the (editable) install, which
        # points at the main checkout: make the scratch tree's own model/ the one its hodata finds.
        (tree / "hodata" / "model").symlink_to(tree / "model", target_is_directory=True)
        for built in (ROOT / "hodata").glob("_jpegregion*.so"):  # the compiled decoder is not committed
            shutil.copy2(built, tree / "hodata" / built.name)
        env = {**os.environ, "PYTHONPATH": str(tree)}
        p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
                            *selection.split()], cwd=tree, env=env, capture_output=True, text=True)
        return p.returncode != 0
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=False)
        shutil.rmtree(work, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--list", action="store_true")
    a = ap.parse_args()
    rows = [m for m in MUTATIONS if a.only is None or m[0] in a.only]
    if a.list:
        for m in rows:
            print(f"{m[0]:<24} {m[1]}")
        return 0
    caught = total = 0
    for name, rel, old, new, selection in rows:
        r = run(name, rel, old, new, selection)
        if r is None:
            continue
        total += 1
        caught += r
        print(f"{'caught ' if r else 'MISSED '} {name:<24} {rel}", flush=True)
    print(f"{caught} of {total} mutations caught ({100 * caught / max(total, 1):.0f} %)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Bad input: bad samples are rejected with their reason and the run goes on; bad arguments exit 2."""

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from helpers import one_line_error, run_hodata

SUBJ = "20200709-subject-01"
SEQ = "20200709_142123"  # sequence index 4: in s0-val
SERIALS = ["836212060125", "839512060362", "840412060917", "841412060263",
           "932122060857", "932122060861", "932122061900", "932122062010"]


def _cam(root, serial):
    return root / SUBJ / SEQ / serial


def _replace(path, data: bytes):
    path.unlink()
    path.write_bytes(data)


def _damage(root):
    """One kind of damage per camera of one sequence; returns serial -> expected words in the reason."""
    c = {s: _cam(root, s) for s in SERIALS}
    (c[SERIALS[0]] / "color_000000.jpg").unlink()
    jpg = (c[SERIALS[1]] / "color_000000.jpg").read_bytes()
    _replace(c[SERIALS[1]] / "color_000000.jpg", jpg[: len(jpg) // 2])
    lab = (c[SERIALS[2]] / "labels_000000.npz").read_bytes()
    _replace(c[SERIALS[2]] / "labels_000000.npz", lab[: len(lab) // 3])
    z = dict(np.load(c[SERIALS[3]] / "labels_000000.npz"))
    z["joint_3d"] = z["joint_3d"][:, :20]
    (c[SERIALS[3]] / "labels_000000.npz").unlink()
    np.savez_compressed(c[SERIALS[3]] / "labels_000000.npz", **z)
    z = dict(np.load(c[SERIALS[4]] / "labels_000000.npz"))
    z["joint_3d"][0, 3, 1] = np.nan
    (c[SERIALS[4]] / "labels_000000.npz").unlink()
    np.savez_compressed(c[SERIALS[4]] / "labels_000000.npz", **z)
    _replace(c[SERIALS[5]] / "color_000000.jpg", b"")
    _replace(c[SERIALS[6]] / "color_000000.jpg", b"not an image at all")
    return {SERIALS[0]: "missing image", SERIALS[1]: "truncated", SERIALS[2]: "corrupt label",
            SERIALS[3]: "shape", SERIALS[4]: "NaN", SERIALS[5]: "empty", SERIALS[6]: "neither JPEG nor PNG"}


def test_bad_samples_are_rejected_and_the_run_finishes(dex_copy, tmp_path):
    expected = _damage(dex_copy)
    out = tmp_path / "out"
    p = run_hodata("convert", "--dataset", "dexycb", "--root", dex_copy, "--split", "s0-val", "--out", out,
                   "--workers", "2", "--no-progress", check=0)
    assert "7 rejected" in p.stdout
    rejects = [json.loads(line) for line in (out / "rejects.jsonl").read_text().splitlines()]
    assert len(rejects) == 7
    by_serial = {r["serial"]: r["reason"] for r in rejects}
    for serial, words in expected.items():
        assert words in by_serial[serial], (serial, by_serial[serial])
    m = json.loads((out / "manifest.json").read_text())
    assert m["counts"]["rejected"] == 7 and m["counts"]["written"] == 160 - 7
    keys = set(pq.read_table(out / "index.parquet", columns=["key"]).column("key").to_pylist())
    assert not any(f"{SEQ}_{s}_" in k for s in expected for k in keys)
    assert any(f"{SEQ}_{SERIALS[7]}_" in k for k in keys)  # the undamaged camera survives
    run_hodata("verify", out, check=0)


def test_strict_stops_at_the_first_bad_sample(dex_copy, tmp_path):
    _damage(dex_copy)
    p = run_hodata("convert", "--dataset", "dexycb", "--root", dex_copy, "--split", "s0-val", "--out", tmp_path / "out",
                   "--strict", "--workers", "1", "--no-progress", check=1)
    assert "--strict" in p.stderr and "missing image" in p.stderr
    assert not (tmp_path / "out" / "manifest.json").exists()


def test_broken_meta_yml_skips_the_sequence_with_a_reason(dex_copy, tmp_path):
    (dex_copy / SUBJ / SEQ / "meta.yml").write_text("serials: [unclosed\n")
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_copy, "--split", "s0-val", "--out", tmp_path / "out",
               "--no-progress", check=0)
    rejects = [json.loads(line) for line in (tmp_path / "out" / "rejects.jsonl").read_text().splitlines()]
    assert len(rejects) == 1 and rejects[0]["sequence"] == SEQ and "meta.yml" in rejects[0]["reason"]
    assert json.loads((tmp_path / "out" / "manifest.json").read_text())["counts"]["written"] == 152


@pytest.mark.parametrize("grasp", ["len", "-1"])
def test_a_grasp_index_out_of_range_skips_the_sequence_with_a_reason(dex_copy, tmp_path, grasp):
    """ycb_grasp_ind equal to the number of objects (one past the end) or negative: that sequence
    is rejected with its reason, every other is converted."""
    import yaml

    meta = dex_copy / SUBJ / SEQ / "meta.yml"
    m = yaml.safe_load(meta.read_text())
    m["ycb_grasp_ind"] = len(m["ycb_ids"]) if grasp == "len" else -1
    meta.write_text(yaml.safe_dump(m))
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_copy, "--split", "s0-val", "--out", tmp_path / "out",
               "--no-progress", check=0)
    rejects = [json.loads(line) for line in (tmp_path / "out" / "rejects.jsonl").read_text().splitlines()]
    assert len(rejects) == 1 and rejects[0]["sequence"] == SEQ and "ycb_grasp_ind" in rejects[0]["reason"]
    assert json.loads((tmp_path / "out" / "manifest.json").read_text())["counts"]["written"] == 152


def test_missing_object_model_rejects_its_samples(dex_copy, tmp_path):
    shutil.rmtree(dex_copy / "models" / "002_master_chef_can")
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_copy, "--split", "minus-val", "--out", tmp_path / "out",
               "--no-progress", check=0)
    rejects = [json.loads(line) for line in (tmp_path / "out" / "rejects.jsonl").read_text().splitlines()]
    assert rejects and all("002_master_chef_can" in r["reason"] for r in rejects)
    m = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert "002_master_chef_can" in m["objects"]["failed"]


def test_wrong_root_is_a_one_line_error(tmp_path):
    (tmp_path / "empty").mkdir()
    for root, words in ((tmp_path / "nope", "not a directory"), (tmp_path / "empty", "not a DexYCB tree")):
        p = run_hodata("convert", "--dataset", "dexycb", "--root", root, "--split", "s0-train", "--out",
                       tmp_path / "o", check=2)
        line = one_line_error(p)
        assert words in line and str(root) in line


def test_unknown_preset_and_bad_arguments(dex_tree, tmp_path):
    p = run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s9-train", "--out", tmp_path / "out",
                   check=2)
    assert "s9-train" in one_line_error(p)
    p = run_hodata("convert", "--dataset", "nosuch", "--root", dex_tree, "--split", "s0-train", "--out", tmp_path / "out",
                   check=2)
    assert "nosuch" in one_line_error(p)
    p = run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", tmp_path / "out",
                   "--partition", "3/2", check=2)
    assert "--partition" in one_line_error(p)
    p = run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", tmp_path / "out",
                   "--with", "normals", check=2)
    assert "normals" in one_line_error(p)


def test_unwritable_out_is_a_one_line_error(dex_tree, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    p = run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out",
                   blocker / "sub", check=2)
    line = one_line_error(p)
    assert "not writable" in line and str(blocker / "sub") in line


def test_incomplete_subject_is_a_one_line_error(dex_copy, tmp_path):
    shutil.rmtree(dex_copy / SUBJ / SEQ)
    p = run_hodata("convert", "--dataset", "dexycb", "--root", dex_copy, "--split", "s0-val", "--out", tmp_path / "out",
                   check=2)
    assert "expected 100 sequence folders" in one_line_error(p)


def test_images_that_do_not_decode_or_lie_about_their_format_are_rejected(dex_copy, tmp_path):
    import os

    import cv2

    c = {s: _cam(dex_copy, s) for s in SERIALS}
    jpg = (c[SERIALS[0]] / "color_000000.jpg").read_bytes()
    # JPEG magic, a valid header and an end marker around garbage entropy data: passes every
    # header check, does not decode.
    sos = jpg.index(b"\xff\xda")
    _replace(c[SERIALS[0]] / "color_000000.jpg", jpg[:sos] + b"\xff\xda\x00\x02" + b"\x00" * 16 + b"\xff\xd9")
    png = cv2.imencode(".png", cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR))[1].tobytes()
    _replace(c[SERIALS[1]] / "color_000000.jpg", png)  # PNG bytes behind a .jpg name
    (c[SERIALS[2]] / "color_000000.jpg").unlink()
    os.mkfifo(c[SERIALS[2]] / "color_000000.jpg")  # would block a reader forever
    (c[SERIALS[3]] / "color_000000.jpg").unlink()
    os.symlink("/dev/zero", c[SERIALS[3]] / "color_000000.jpg")  # would exhaust memory
    out = tmp_path / "out"
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "hodata", "convert", "--dataset", "dexycb", "--root", str(dex_copy),
                        "--split", "s0-val", "--out", str(out), "--workers", "2", "--no-progress"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-1500:]
    by_serial = {r["serial"]: r["reason"] for r in map(json.loads, (out / "rejects.jsonl").read_text().splitlines())}
    assert "do not decode" in by_serial[SERIALS[0]]
    assert "holds PNG data" in by_serial[SERIALS[1]]
    assert "not a regular file" in by_serial[SERIALS[2]] and "not a regular file" in by_serial[SERIALS[3]]
    assert not list(out.glob("*.png"))
    run_hodata("verify", out, check=0)  # a fresh output passes its own verify


def test_strict_also_stops_at_plan_rejects(dex_copy, tmp_path):
    (dex_copy / SUBJ / SEQ / "meta.yml").write_text("serials: [unclosed\n")  # a skipped sequence, nothing else
    p = run_hodata("convert", "--dataset", "dexycb", "--root", dex_copy, "--split", "s0-val", "--out",
                   tmp_path / "out", "--strict", "--no-progress", check=1)
    assert "--strict" in p.stderr and "meta.yml" in p.stderr and "Traceback" not in p.stderr
    # the stop names the skipped sequence (a sequence reject has no sample key), then its reason
    assert f"hodata: stopped (--strict) at the first bad sample: {SEQ}: " in p.stderr, p.stderr


def test_a_huge_num_frames_is_a_sequence_reject(dex_copy, tmp_path):
    import yaml

    meta = dex_copy / SUBJ / SEQ / "meta.yml"
    m = yaml.safe_load(meta.read_text())
    m["num_frames"] = 10 ** 12
    meta.write_text(yaml.safe_dump(m))
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_copy, "--split", "s0-val", "--out", tmp_path / "out",
               "--no-progress", "--dry-run", check=0)
    rejects = [json.loads(line) for line in (tmp_path / "out" / "rejects.jsonl").read_text().splitlines()]
    assert len(rejects) == 1 and "num_frames" in rejects[0]["reason"]


def test_inspect_generate_and_interrupt_give_one_line_not_a_traceback(dex_tree, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", out,
               "--no-progress", "--shard-size", "40", check=0)
    assert "png or .jpg" in one_line_error(run_hodata("inspect", out, "--index", "0", "--out", tmp_path / "x.txt", check=2))
    assert "0..9" in one_line_error(run_hodata("generate", "dexycb", "--out", tmp_path / "g", "--subjects", "11", check=2))
    shard = out / "dexycb-s0-val-000000.tar"
    import tarfile

    with tarfile.open(shard) as tf:
        meta = next(m for m in tf.getmembers() if m.name.endswith(".meta.json"))
    data = bytearray(shard.read_bytes())
    data[meta.offset_data:meta.offset_data + meta.size] = b"#" * meta.size  # the first sample's meta.json
    shard.write_bytes(bytes(data))
    p = run_hodata("inspect", out, "--index", "0", "--out", tmp_path / "x.png")
    assert p.returncode == 2 and "damaged" in one_line_error(p)
    # Ctrl-C during a 2-worker conversion: one line from the main process, no worker traces
    cmd = [sys.executable, "-m", "hodata", "convert", "--dataset", "dexycb", "--root", str(dex_tree), "--split",
           "s0-train", "--out", str(tmp_path / "int"), "--shard-size", "5", "--workers", "2", "--no-progress"]
    # SIGINT as a terminal leaves it: a suite started in the background ('&') runs with it ignored,
    # and an ignored SIGINT is inherited through exec
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 60
    while time.time() < deadline and len(list((tmp_path / "int").glob("*_stats.json"))) < 2:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)  # the terminal sends it to the whole process group
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err and "KeyboardInterrupt" not in err, err[-1500:]
    assert "interrupted" in err


def test_a_scaled_dexycb_object_pose_is_rejected(dex_copy, tmp_path):
    import yaml

    m = yaml.safe_load((dex_copy / SUBJ / SEQ / "meta.yml").read_text())
    path = _cam(dex_copy, SERIALS[0]) / "labels_000000.npz"
    z = dict(np.load(path))
    z["pose_y"][m["ycb_grasp_ind"], :, :3] *= 1.5  # rotation x scale: ObMan's convention, not DexYCB's
    path.unlink()
    np.savez_compressed(path, **z)
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_copy, "--split", "s0-val", "--out", tmp_path / "out",
               "--no-progress", check=0)
    rejects = [json.loads(line) for line in (tmp_path / "out" / "rejects.jsonl").read_text().splitlines()]
    assert len(rejects) == 1 and rejects[0]["serial"] == SERIALS[0] and "not a rotation" in rejects[0]["reason"]


def test_cli_suggests_names_accepts_toolkit_spellings_and_prints_usage(dex_tree, tmp_path):
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "hodata"], capture_output=True, text=True)
    assert p.returncode == 2 and "usage: hodata" in p.stderr and "convert" in p.stderr
    assert "did you mean 'dexycb'" in one_line_error(run_hodata("presets", "--dataset", "dexyc", check=2))
    line = one_line_error(run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-trian",
                                     "--out", tmp_path / "a", check=2))
    assert "did you mean 's0-train'" in line
    line = one_line_error(run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val",
                                     "--out", tmp_path / "a", "--shard-sise", "3", check=2))
    assert "did you mean --shard-size" in line
    # the toolkit's own spelling of a split, and the summary line's official size and rejects pointer
    p = run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "S0_VAL", "--out", tmp_path / "b",
                   "--no-progress", "--dry-run", check=0)
    assert "dexycb s0-val" in p.stdout and "official size 23,200" in p.stdout


def test_stats_without_matplotlib_is_one_line(dex_tree, tmp_path):
    import subprocess
    import sys

    out = tmp_path / "o"
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", out,
               "--no-progress", check=0)
    code = ("import sys; sys.modules['matplotlib'] = None\nfrom hodata.cli import main\n"
            f"sys.exit(main(['stats', {str(out)!r}, '--out', {str(tmp_path / 'r')!r}]))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "pip install 'hodata[report]'" in p.stderr


def test_a_preset_that_selects_nothing_is_one_line_unless_allowed(dex_tree, tmp_path):
    """The small tree has subject 1 only; s1-test takes subjects 8 and 9: no silent empty output."""
    for extra in ((), ("--dry-run",)):
        out = tmp_path / f"o{len(extra)}"
        p = run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s1-test", "--out", out,
                       "--no-progress", *extra)
        assert p.returncode == 2, p.stderr
        line = one_line_error(p)
        assert "s1-test" in line and "lacks" in line and "subject-09" in line and "--allow-empty" in line, line
        assert not list(out.glob("*.tar")) and not (out / "manifest.json").exists()
    p = run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s1-test", "--out",
                   tmp_path / "allowed", "--no-progress", "--allow-empty", check=0)
    assert "0 samples" in p.stdout


def test_a_root_one_level_too_high_or_too_low_names_the_folder_that_looks_right(dex_tree, tmp_path):
    """The usual slip: --root at the download folder that holds the tree, or inside the tree."""
    from hodata.synthetic import obman

    for wrong in (dex_tree.parent, dex_tree / "calibration"):
        p = run_hodata("convert", "--dataset", "dexycb", "--root", wrong, "--split", "s0-val", "--out",
                       tmp_path / "o", check=2)
        assert one_line_error(p).endswith(f"looks like one: --root {dex_tree}"), p.stderr
    g = obman.generate(tmp_path / "dl" / "obman", tmp_path / "dl" / "sn")
    for wrong in (g.root.parent, g.root / "train", g.root / "train" / "meta"):
        p = run_hodata("convert", "--dataset", "obman", "--root", wrong, "--shapenet-root", g.shapenet_root,
                       "--split", "train", "--out", tmp_path / "o", check=2)
        msg = one_line_error(p)
        assert ("looks like one: --root " + str(g.root)) in msg or wrong == g.root / "train" / "meta", msg
    # nothing that looks right nearby: the message stays the plain one
    p = run_hodata("convert", "--dataset", "ho3d", "--root", g.root, "--split", "train", "--out", tmp_path / "o",
                   check=2)
    assert "not an HO-3D tree" in one_line_error(p) and "looks like one" not in one_line_error(p)


def test_a_seg_of_the_wrong_size_is_a_reject_when_seg_is_asked_for(dex_copy, tmp_path):
    """--with seg: a labels file whose seg is not 480x640 rejects that frame, naming the file;
    without --with seg the same frame converts (its seg is not read)."""
    path = _cam(dex_copy, SERIALS[7]) / "labels_000000.npz"
    z = dict(np.load(path))
    z["seg"] = z["seg"][:240]
    path.unlink()
    np.savez_compressed(path, **z)
    out = tmp_path / "out"
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_copy, "--split", "s0-val", "--out", out,
               "--with", "seg", "--workers", "1", "--no-progress", check=0)
    rejects = [json.loads(line) for line in (out / "rejects.jsonl").read_text().splitlines()]
    assert [(r["serial"], r["reason"]) for r in rejects] == [(SERIALS[7], f"{path}: seg missing or not 480x640")]
    plain = tmp_path / "plain"
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_copy, "--split", "s0-val", "--out", plain,
               "--workers", "1", "--no-progress", check=0)
    assert (plain / "rejects.jsonl").read_text() == ""

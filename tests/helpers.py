"""Independent readers used by the tests (deliberately not hodata's code)."""

import io
import json
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np

# Designed hand-object distances (mm), cycled over (sequence, frame) scenes of the small tree.
DISTANCES_MM = (9.9, 10.1, 3.0, 25.0)


def run_hodata(*args, check=None, env=None):
    """Run the real command line in a subprocess (``env``: its whole environment, default this
    process's); returns CompletedProcess."""
    p = subprocess.run([sys.executable, "-m", "hodata", *map(str, args)], capture_output=True, text=True, env=env)
    if check is not None:
        assert p.returncode == check, f"exit {p.returncode}\nstdout:\n{p.stdout}\nstderr:\n{p.stderr}"
    return p


def convert_dexycb(root, split, out, *extra):
    """``hodata convert`` of a DexYCB tree's preset into ``out`` (must succeed); returns ``out``."""
    run_hodata("convert", "--dataset", "dexycb", "--root", root, "--split", split, "--out", out, "--no-progress",
               *extra, check=0)
    return out


def one_line_error(p) -> str:
    """The single 'hodata: error: ...' line of a failed run (warnings may precede it; no traceback)."""
    assert "Traceback" not in p.stderr, p.stderr
    errors = [line for line in p.stderr.splitlines() if line.startswith("hodata: error:")]
    assert len(errors) == 1, p.stderr
    return errors[0]


def read_obj_vertices(path: Path) -> np.ndarray:
    """Parse the 'v x y z' lines of an OBJ file."""
    rows = [line.split()[1:4] for line in Path(path).read_text().splitlines() if line.startswith("v ")]
    return np.array(rows, dtype=np.float64)


def tar_samples(path: Path) -> list[tuple[str, dict]]:
    """Samples of a shard as (key, {suffix: bytes}), grouped by the part before the first dot."""
    out = []
    with tarfile.open(path) as tf:
        for m in tf.getmembers():
            key, _, suffix = m.name.partition(".")
            data = tf.extractfile(m).read()
            if not out or out[-1][0] != key:
                out.append((key, {}))
            out[-1][1][suffix] = data
    return out


def npy(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


def manifest(out: Path) -> dict:
    return json.loads((Path(out) / "manifest.json").read_text())


def shard_hashes(out: Path) -> dict:
    import hashlib

    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(Path(out).glob("*.tar"))}


def jpeg_bytes(w, h):
    """A grey w x h JPEG."""
    import cv2

    ok, buf = cv2.imencode(".jpg", np.full((h, w, 3), 128, np.uint8))
    return buf.tobytes()


def png_bytes(w, h, dtype=np.uint8):
    """A black one-channel w x h PNG of ``dtype``."""
    import cv2

    ok, buf = cv2.imencode(".png", np.zeros((h, w), dtype))
    return buf.tobytes()


def schema_sample(**arrays):
    """A 64 x 48 schema sample with the given arrays."""
    from hodata import schema

    return schema.make_sample(key="k_1", dataset="t", image=jpeg_bytes(64, 48), ids={"a": 1}, side="right",
                              object_id="obj", arrays=arrays)


def sha256s(folder) -> dict[str, str]:
    """{relative path: sha256} of every file under ``folder``."""
    import hashlib

    folder = Path(folder)
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}

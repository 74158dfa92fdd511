import os
import shutil
from pathlib import Path

import pytest

from helpers import DISTANCES_MM
from hodata.synthetic import dexycb as gen_dexycb


@pytest.fixture(scope="session", autouse=True)
def _private_cache(tmp_path_factory):
    """Mesh cache of this test session only (subprocesses inherit it), never ~/.cache."""
    import os

    os.environ["HODATA_CACHE"] = str(tmp_path_factory.mktemp("hodata_cache"))
    # Subprocesses (`python -m hodata ...`) import the hodata this session imported: under a
    # mutation tool that is its mutated copy (mutmut's mutants/), not the editable install.
    import hodata

    here = str(Path(hodata.__file__).resolve().parents[1])
    os.environ["PYTHONPATH"] = os.pathsep.join([here, *filter(None, [os.environ.get("PYTHONPATH")])])
    if os.environ.get("PYTEST_XDIST_WORKER"):
        # Two workers share the two cores: one compute thread each (and in their subprocesses),
        # or torch's spinning threads fight each other for the cores.
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        try:
            import torch

            torch.set_num_threads(1)
        except ImportError:
            pass
    # Real MANO files (if the user has them) are only for the test that asks for them: conversions
    # in the other tests must not pick them up.
    real = os.environ.pop("HODATA_MANO_DIR", None)
    if real:
        os.environ["HODATA_REAL_MANO_DIR"] = real


def shared_once(tmp_path_factory, name: str, build) -> Path:
    """``build(folder)`` once per test run, even under pytest-xdist (scripts/test.sh runs two
    workers): the first worker builds it under a lock in the folder the workers share, the others
    wait and reuse it. Only for trees the tests never change (``dex_copy`` copies)."""
    from filelock import FileLock

    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    folder, done = shared / name, shared / f"{name}.done"
    with FileLock(str(shared / f"{name}.lock")):
        if not done.exists():
            if folder.exists():  # a build that died half-way
                shutil.rmtree(folder)
            folder.mkdir(parents=True)
            build(folder)
            done.touch()
    return folder


@pytest.fixture(scope="session")
def dex_tree(tmp_path_factory) -> Path:
    """Subject 01 with its 100 real sequences, 8 cameras, 1 frame each (800 images)."""
    return shared_once(tmp_path_factory, "dexycb", lambda d: gen_dexycb.generate(
        d / "DexYCB", subjects=(0,), frames_per_sequence=1, distances_mm=DISTANCES_MM, p_no_hand=0.06,
        p_no_object=0.06, seed=1)) / "DexYCB"


@pytest.fixture(scope="session")
def meta_tree(tmp_path_factory) -> Path:
    """All 10 subjects x 100 sequences with the real frame counts; meta.yml only (no frames)."""
    return shared_once(tmp_path_factory, "dexycb_meta", lambda d: gen_dexycb.generate(
        d / "DexYCB", subjects=range(10), frames_per_sequence=None, meta_only=True)) / "DexYCB"


@pytest.fixture()
def dex_copy(dex_tree, tmp_path) -> Path:
    """A private copy of the small tree that a test may damage."""
    dst = tmp_path / "DexYCB"
    shutil.copytree(dex_tree, dst)
    return dst


@pytest.fixture(scope="session")
def mano_right(tmp_path_factory):
    """The right hand of the synthetic MANO-shaped asset (not a hand model; tests only)."""
    from hodata import mano
    from hodata.synthetic import mano_synth

    d = tmp_path_factory.mktemp("mano_model")
    mano_synth.write_synthetic_mano(d)
    return mano.load_mano(d / "MANO_RIGHT.pkl", use_cache=False)


@pytest.fixture(scope="session")
def minus_val(dex_tree, tmp_path_factory):
    """DexYCB⁻ minus-val of the small tree, 20-sample shards (the model tests' data)."""
    from helpers import convert_dexycb

    return shared_once(tmp_path_factory, "model_data", lambda d: convert_dexycb(
        dex_tree, "minus-val", d / "minus-val", "--shard-size", "20")) / "minus-val"


# The longest files first (measured, 2026-12-18): under pytest-xdist (scripts/test.sh, whole files
# per worker, --no-loadscope-reorder so that xdist keeps this order) a long file that starts last
# leaves the other core idle while it runs.
LONGEST_FIRST = ("test_learnability.py", "test_model_exchange.py", "test_stream.py", "test_s3.py", "test_model.py",
                 "test_oakink.py", "test_writer.py", "test_verify.py", "test_cli_basics.py", "test_bad_input.py",
                 "test_train_options.py", "test_remote.py", "test_dexycb_splits.py", "test_browse.py", "test_report.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order

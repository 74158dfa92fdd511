"""The typed contract every dataset source keeps: frozen, validated options whose fingerprint
is plain JSON; presets resolved to objects; filter stages as data; enumerate's typed result."""

import dataclasses
import json

import pytest

from hodata.conversion.plan import _check_columns
from hodata.errors import UsageError
from hodata.sources import SOURCES
from hodata.sources.base import Candidates, FilterStage, Preset, Source, SourceOptions


def test_every_source_declares_options_presets_and_columns():
    for name, cls in SOURCES.items():
        assert cls.name == name
        assert issubclass(cls.Options, SourceOptions) and cls.Options.__dataclass_params__.frozen
        for pname, preset in cls.PRESETS.items():
            assert isinstance(preset, Preset) and preset.name == pname
            assert all(isinstance(st, FilterStage) for st in preset.filters)
        # every CLI flag of a source is a field of its options (one name per fact)
        fields = {f.name for f in dataclasses.fields(cls.Options)}
        for opt in cls.cli_options():
            assert opt.flag[2:].replace("-", "_") in fields, (name, opt.flag)


def test_options_are_validated_frozen_and_json_plain():
    from hodata.sources.dexycb import DexYCB
    from hodata.sources.obman import ObMan

    with pytest.raises(UsageError, match="--contact-mm 0.0: must be > 0"):
        DexYCB.Options(contact_mm=0)
    with pytest.raises(UsageError, match="--contact-points vertices"):
        DexYCB.Options(contact_points="vertices")
    with pytest.raises(UsageError, match="contact_points"):  # a misspelt key names the closest one
        DexYCB.Options.from_dict({"contact_point": "verts"})
    o = DexYCB.Options(contact_mm=5)
    assert o.contact_mm == 5.0 and isinstance(o.contact_mm, float)
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.contact_mm = 7.0
    assert o.to_dict() == {"contact_mm": 5.0, "contact_points": "joints"}  # None (no --mano-dir) left out
    ob = ObMan.Options(shapenet_root="/x", categories="mug, bottle")
    # names in synset order: bottle 02876657 < mug 03797390
    assert ob.categories == ("bottle", "mug")
    d = ob.to_dict()
    assert json.loads(json.dumps(d)) == d and d["categories"] == ["bottle", "mug"]
    assert ObMan.Options(shapenet_root="/x", categories=("03797390",)).categories == ("mug",)
    with pytest.raises(UsageError, match="--shapenet-root is required"):
        ObMan.Options()


def test_filter_stages_take_their_parameters_from_the_options():
    from hodata.sources.dexycb import PRESETS as DEX, DexYCB
    from hodata.sources.fhb import PRESETS as FHB_PRESETS, FHB

    class _Bare(DexYCB):  # the stage description needs the options only, not a tree
        def __init__(self, options):
            self.options = options

    src = _Bare(DexYCB.Options(contact_mm=7.5, contact_points="verts"))
    stages = src.filter_stages(DEX["minus-val"])
    assert [s["name"] for s in stages] == ["annotated", "contact"]
    assert stages[1]["params"] == {"contact_mm": 7.5, "points": "verts"} and stages[0]["params"] == {}
    assert src.filter_stages(DEX["s0-val"]) == []

    class _BareFHB(FHB):
        def __init__(self, options):
            self.options = options

    f = _BareFHB(FHB.Options(contact_mm=12))
    st = f.filter_stages(FHB_PRESETS["minus-test"])
    assert [s["name"] for s in st] == ["object_pose", "no_milk", "contact"]
    assert st[1]["params"] == {"excluded": ["milk"]} and st[2]["params"] == {"contact_mm": 12.0, "points": "joints"}


def test_presets_resolve_once_to_objects():
    from hodata.sources.dexycb import DexYCB

    p = DexYCB.resolve_preset("S0_Val")
    assert p is DexYCB.PRESETS["s0-val"] and DexYCB.resolve_preset(p) is p
    with pytest.raises(UsageError, match="s0-val"):
        DexYCB.resolve_preset("s0-vla")
    from hodata.sources.fhb import FHB

    with pytest.raises(UsageError, match="not a dexycb preset"):
        DexYCB.resolve_preset(FHB.PRESETS["minus-train"])


def test_enumerate_result_is_checked_against_the_declared_columns():
    class _Src:
        name = "t"
        id_columns = {"seq": "string"}

    ok = Candidates({"key": ["a"], "object_id": [""], "seq": ["s"], "_x": [1]}, private=("_x",))
    _check_columns(_Src, ok)
    assert ok.total == 1 and ok.rejects == [] and ok.stages == []
    with pytest.raises(TypeError, match="expected"):  # an undeclared private column
        _check_columns(_Src, Candidates({"key": ["a"], "object_id": [""], "seq": ["s"], "_x": [1]}))
    with pytest.raises(ValueError, match="differ in length"):
        Candidates({"key": ["a", "b"], "object_id": [""]})


def test_sources_on_generated_trees_keep_the_contract(dex_tree, tmp_path):
    from hodata.synthetic import generator

    roots = {"dexycb": (dex_tree, {}),
             "ho3d": (generator("ho3d").generate(tmp_path / "ho3d", frames_per_sequence=1).root, {}),
             "fhb": (generator("fhb").generate(tmp_path / "fhb", with_images=False).root, {}),
             "obman": (generator("obman").generate(tmp_path / "ob", tmp_path / "sn").root,
                       {"shapenet_root": str(tmp_path / "sn"), "categories": ["mug"]})}
    for name, (root, opts) in roots.items():
        cls = SOURCES[name]
        src = cls(root, opts)
        assert isinstance(src, Source)
        fp = src.fingerprint()
        assert json.loads(json.dumps(fp)) == fp  # equal to its own JSON: a resumed run compares equal
        for preset in cls.PRESETS.values():
            try:
                cands = src.enumerate(preset)
            except UsageError:  # a preset whose part of the tree the small generator does not make
                continue
            assert isinstance(cands, Candidates)
            _check_columns(src, cands)
            assert not any(c in cands.private for c in ("key", "object_id", *cls.id_columns))


def test_input_files_are_the_files_read_opens(dex_tree, tmp_path):
    """Every source names the per-sample files its read() opens (the shard writer reads them
    ahead): each exists, and without any one of them read() rejects the sample naming it."""
    from hodata.errors import SampleError
    from hodata.synthetic import generator

    roots = {"dexycb": (dex_tree, {}, "s0-val", ("depth",)),
             "ho3d": (generator("ho3d").generate(tmp_path / "ho3d", frames_per_sequence=1).root, {}, "train", ()),
             "fhb": (generator("fhb").generate(tmp_path / "fhb").root, {}, "action-train", ()),
             "obman": (generator("obman").generate(tmp_path / "ob", tmp_path / "sn").root,
                       {"shapenet_root": str(tmp_path / "sn")}, "train", ())}
    for name, (root, opts, preset, extras) in roots.items():
        src = SOURCES[name](root, opts)
        cands = src.enumerate(src.preset(preset))
        row = {c: v[0] for c, v in cands.columns.items()}
        row.update(source_index=0, plan_index=0)
        files = src.input_files(row, extras)
        assert files and all(f.is_file() for f in files), (name, files)
        src.read(row, extras)
        for f in files:
            away = f.with_name(f.name + ".away")
            f.rename(away)
            try:
                with pytest.raises(SampleError, match=f.name.replace(".", r"\.")):
                    src.read(row, extras)
            finally:
                away.rename(f)


def test_read_ahead_never_blocks_or_fails(tmp_path):
    import os
    import time

    from hodata.files import read_ahead

    regular = tmp_path / "a.bin"
    regular.write_bytes(b"x" * 10000)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)  # opening it for reading without O_NONBLOCK would wait for a writer forever
    link = tmp_path / "zero"
    link.symlink_to("/dev/zero")
    t = time.monotonic()
    read_ahead([regular, fifo, link, tmp_path / "missing", tmp_path])
    assert time.monotonic() - t < 5


def test_read_regular_file_refuses_what_could_block_or_exhaust(tmp_path):
    import os

    from hodata.files import read_regular_file

    data = bytes(range(256)) * 1000
    (tmp_path / "f").write_bytes(data)
    assert read_regular_file(tmp_path / "f") == data and read_regular_file(tmp_path / "f", len(data)) == data
    with pytest.raises(ValueError, match="more than 100"):
        read_regular_file(tmp_path / "f", 100)
    os.mkfifo(tmp_path / "fifo")
    (tmp_path / "zero").symlink_to("/dev/zero")
    for p in (tmp_path / "fifo", tmp_path / "zero", tmp_path):
        with pytest.raises(ValueError, match="not a regular file"):
            read_regular_file(p)
    with pytest.raises(FileNotFoundError):
        read_regular_file(tmp_path / "missing")


def test_read_yaml_gives_safe_loads_objects_and_refuses_fifos(dex_tree, tmp_path):
    """The libyaml-backed reader returns exactly what PyYAML's pure-Python safe_load returns, on
    every YAML file of a generated DexYCB tree, and a FIFO in a YAML's place is refused."""
    import os

    import yaml

    from hodata.errors import SampleError
    from hodata.sources.reading import read_yaml

    files = sorted(dex_tree.rglob("*.yml"))
    assert len(files) > 100
    for f in files:
        assert read_yaml(f) == yaml.safe_load(f.read_text()), f
    os.mkfifo(tmp_path / "meta.yml")
    with pytest.raises(SampleError, match="not a regular file"):
        read_yaml(tmp_path / "meta.yml")

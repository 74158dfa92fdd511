"""Outputs read by the tools of the field as their users call them: Hugging Face ``datasets``
with no argument but the folder, and index.parquet tables of different datasets combined."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from helpers import convert_dexycb, run_hodata


@pytest.fixture(scope="module")
def two_outputs(dex_tree, tmp_path_factory):
    """DexYCB s0-val (JPEG; some frames without hand or object) and HO-3D train (PNG)."""
    from hodata.synthetic import generator

    base = tmp_path_factory.mktemp("interop")
    dex = convert_dexycb(dex_tree, "s0-val", base / "dexycb-s0-val", "--shard-size", "40")
    root = generator("ho3d").generate(base / "HO3D", frames_per_sequence=1).root
    ho3d = base / "ho3d-train"
    run_hodata("convert", "--dataset", "ho3d", "--root", root, "--split", "train", "--out", ho3d,
               "--shard-size", "4", "--no-progress", check=0)
    return dex, ho3d


def _hf(monkeypatch, tmp_path):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf"))
    return pytest.importorskip("datasets")


def test_load_dataset_with_only_the_folder_gives_every_sample(two_outputs, monkeypatch, tmp_path):
    datasets = _hf(monkeypatch, tmp_path)
    dex, ho3d = two_outputs
    card = (dex / "README.md").read_text()
    assert "config_name: default" in card and "split: validation" in card  # s0-val is a validation split
    for out, split in ((dex, "validation"), (ho3d, "train")):
        keys = pq.read_table(out / "index.parquet", columns=["key"]).column("key").to_pylist()
        ds = datasets.load_dataset(str(out), split=split)
        assert len(ds) == len(keys) and sorted(ds["__key__"]) == sorted(keys)
        row = ds[0]
        img = row.get("rgb.jpg") or row.get("rgb.png")
        meta = pq.read_table(out / "index.parquet").to_pylist()[keys.index(row["__key__"])]
        assert img.size == (meta["width"], meta["height"])
        assert np.asarray(row["joints3d.npy"], np.float32).shape == (21, 3)
        assert {"shard", "count", "rows"}.isdisjoint(ds.column_names)  # no stats file taken for data


def test_outputs_with_different_image_formats_mix_by_the_readme_recipe(two_outputs, monkeypatch, tmp_path):
    datasets = _hf(monkeypatch, tmp_path)
    dex, ho3d = two_outputs

    # the README's recipe
    def common(ds):
        image = "rgb.png" if "rgb.png" in ds.column_names else "rgb.jpg"
        return ds.rename_column(image, "rgb").select_columns(["__key__", "rgb", "intrinsics.npy", "joints3d.npy"])

    a = datasets.load_dataset(str(dex), split="validation")
    b = datasets.load_dataset(str(ho3d), split="train")
    mixed = datasets.concatenate_datasets([common(a), common(b)])
    assert len(mixed) == len(a) + len(b)
    assert all(img is not None for img in mixed["rgb"])
    assert {k.split("_")[0] for k in mixed["__key__"]} == {"dexycb", "ho3d"}


def test_index_tables_of_two_datasets_combine_with_nulls_for_missing_values(two_outputs):
    dex, ho3d = two_outputs
    tables = [pq.read_table(d / "index.parquet") for d in two_outputs]
    for t, name in zip(tables, ("dexycb", "ho3d")):
        assert t.schema.field("frame").type == pa.int64()
        assert set(t.column("dataset").to_pylist()) == {name}
        info = json.loads(t.schema.metadata[b"hodata"])
        assert info["dataset"] == name and info["tool"] == "hodata"
    both = pa.concat_tables(tables, promote_options="default")
    assert both.num_rows == sum(t.num_rows for t in tables)
    # a missing distance is null (counted as missing), never NaN
    dist = both.column("hand_obj_dist_mm")
    values = dist.to_pylist()
    assert not any(v is not None and np.isnan(v) for v in values)
    present = [v for v in values if v is not None]
    assert dist.null_count == len(values) - len(present) > 0  # DexYCB frames without a hand or an object
    assert pc.mean(dist).as_py() == pytest.approx(np.mean(present), rel=1e-6)
    has = both.column("has_hand3d").to_pylist()
    wz = both.column("wrist_z").to_pylist()
    assert all((z is None) == (not h) for z, h in zip(wz, has) if not h) and all(z is not None for z, h in zip(wz, has) if h)


def test_an_unfinished_output_cannot_be_loaded_by_mistake(dex_tree, monkeypatch, tmp_path):
    """Half a conversion (one partition of two: shards and stats files on disk, no index or
    manifest) is refused by ``load_dataset`` instead of loading the stats files or the shards so
    far; the other partition finishes it and the same call gives every sample."""
    datasets = _hf(monkeypatch, tmp_path)
    out = tmp_path / "half"
    args = ("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", out,
            "--shard-size", "30", "--no-progress")
    run_hodata(*args, "--partition", "0/2", check=0)
    assert list(out.glob("*_stats.json")) and list(out.glob("*.tar")) and not (out / "index.parquet").exists()
    assert "Conversion in progress" in (out / "README.md").read_text()
    with pytest.raises(Exception, match="data files"):
        datasets.load_dataset(str(out), split="train")
    run_hodata(*args, "--partition", "1/2", check=0)
    keys = pq.read_table(out / "index.parquet", columns=["key"]).column("key").to_pylist()
    ds = datasets.load_dataset(str(out), split="validation")
    assert sorted(ds["__key__"]) == sorted(keys) and len(keys) > 30

"""The model learns from pixels: trained briefly on generated ObMan, it beats the mean predictor
on held-out samples, in eval mode. (The full figures, with the exchange and over seeds, come
from ``benchmarks/bench_learn.py``; this is its small version, a few CPU minutes.)"""

import warnings
from pathlib import Path

import pytest
import yaml

torch = pytest.importorskip("torch")

from helpers import run_hodata  # noqa: E402

RECIPE = Path(__file__).resolve().parents[1] / "pipelines" / "learnability.yaml"


@pytest.fixture(scope="module")
def obman_sets(tmp_path_factory):
    from hodata.synthetic import obman

    d = tmp_path_factory.mktemp("learn")
    obman.generate(d / "a" / "obman", d / "a" / "sn", {"train": 480, "val": 1, "test": 1}, seed=0)
    obman.generate(d / "b" / "obman", d / "b" / "sn", {"train": 64, "val": 1, "test": 1}, seed=1)
    out = {}
    for name, src in (("train", "a"), ("heldout", "b")):
        out[name] = d / name
        run_hodata("convert", "--dataset", "obman", "--root", d / src / "obman", "--shapenet-root", d / src / "sn",
                   "--split", "train", "--out", out[name], "--workers", "2", "--no-progress", check=0)
    return out


def test_the_generated_images_show_the_hand_the_labels_describe(obman_sets):
    """The hand's projected joints fall on rendered hand pixels (not background), so the images
    carry the pose the annotations give."""
    import numpy as np

    from hodata.stream import LoaderConfig, make_loader

    b = next(iter(make_loader(LoaderConfig(dirs=[obman_sets["train"]], mode="eval", batch_size=16,
                                           num_workers=0, crop_size=64))))
    img = b["image"].numpy().astype(float)
    uv = b["joints2d"].numpy()
    bg = []
    for k in range(len(img)):
        # joints inside the crop land on pixels that differ from the crop's median (the background)
        inside = [(int(u), int(v)) for u, v in uv[k] if 0 <= u < 64 and 0 <= v < 64]
        med = np.median(img[k].reshape(3, -1), axis=1)
        bg.append(np.mean([np.abs(img[k][:, v, u] - med).sum() > 30 for u, v in inside]))
    assert np.mean(bg) > 0.6, bg


def test_a_short_training_beats_the_mean_predictor_on_held_out_data(obman_sets, tmp_path):
    from hodata.model.baselines import mean_predictor
    from hodata.model.scoring import predict, score
    from hodata.model.train import make_loader, train

    cfg = yaml.safe_load(RECIPE.read_text())
    cfg.update(out=str(tmp_path / "run"), train=[str(obman_sets["train"])], max_steps=150, seed=0)
    cfg["model"] = {**cfg["model"], "exchange": "none"}  # the exchange's figures: bench_learn.py
    # batch 8, not the recipe's 16: for the same few CPU minutes, 150 steps of 8 learn more than
    # 80 of 16 (measured: 0.79x against 0.83x the mean predictor's hand error)
    cfg["loader"] = {**cfg["loader"], "batch_size": 8}
    # One compute thread under xdist (tests/conftest.py), as every test: this test starts first
    # (the longest file), beside the other worker's files, and two threads there spun on a
    # shared core (254 s against ~100 s alone).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = train(cfg, progress=False)
    assert res["state"]["step"] == cfg["max_steps"]
    from hodata.model.checkpoint import load_checkpoint
    from hodata.model.train import build_model

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        net = build_model(dict(cfg, init_from="x"))
    net.load_state_dict(load_checkpoint(tmp_path / "run" / "final.pt")["model"])
    net.eval()
    mean = mean_predictor(net, make_loader(cfg, [obman_sets["train"]], "eval"), candidates=40)
    got = score(predict(net, make_loader(cfg, [obman_sets["heldout"]], "eval")))
    base = score(predict(mean, make_loader(cfg, [obman_sets["heldout"]], "eval")))
    assert got["samples"] == base["samples"] == 64
    assert got["hand_error_mm"] <= 0.85 * base["hand_error_mm"], (got["hand_error_mm"], base["hand_error_mm"])
    assert got["object_chamfer_mm2"] <= base["object_chamfer_mm2"], (got["object_chamfer_mm2"],
                                                                     base["object_chamfer_mm2"])

"""The model package: ResNet-18 names, template, graph convolution, associative loss,
overfitting, exact checkpoint resumption, the pipeline runner."""

import json
import math

import numpy as np
import pytest
import yaml

torch = pytest.importorskip("torch")

from helpers import run_hodata  # noqa: E402
from hodata.model.agcn import AttentionGuidedGraphConv  # noqa: E402
from hodata.model.config import ModelConfig  # noqa: E402
from hodata.model.icosphere import icosphere  # noqa: E402
from hodata.model.losses import associative_loss, total_loss  # noqa: E402
from hodata.model.network import CollaborativeNet  # noqa: E402
from hodata.model.resnet import ResNet18, load_backbone_weights  # noqa: E402


def test_resnet18_has_torchvisions_names_and_sizes(tmp_path):
    net = ResNet18()
    sd = net.state_dict()
    assert len(sd) == 122  # 62 parameters + 60 BN buffers
    assert sum(p.numel() for p in net.parameters()) == 11_689_512
    assert tuple(sd["conv1.weight"].shape) == (64, 3, 7, 7)
    assert tuple(sd["layer2.0.downsample.0.weight"].shape) == (128, 64, 1, 1)
    assert "layer1.0.downsample.0.weight" not in sd and tuple(sd["fc.weight"].shape) == (1000, 512)
    other = ResNet18()
    path = tmp_path / "resnet18-xxxx.pth"
    torch.save(other.state_dict(), path)
    with pytest.raises(ValueError, match="not the ImageNet"):  # another file is refused ...
        load_backbone_weights(net, path)
    with pytest.warns(UserWarning, match="not the ImageNet"):  # ... unless explicitly allowed
        load_backbone_weights(net, path, allow_other=True)
    broken = tmp_path / "resnet18-broken.pth"
    broken.write_bytes(path.read_bytes()[:5000])
    with pytest.raises(ValueError, match="not a readable weight file"):
        load_backbone_weights(net, broken, allow_other=True)
    small = tmp_path / "resnet18-small.pth"
    torch.save({k: v for k, v in other.state_dict().items() if not k.startswith("layer4")}, small)
    with pytest.raises(ValueError, match="does not fit ResNet-18"):
        load_backbone_weights(net, small, allow_other=True)
    assert torch.equal(net.state_dict()["layer3.1.conv2.weight"], other.state_dict()["layer3.1.conv2.weight"])
    x = torch.randn(1, 3, 256, 256)
    assert net.eval()(x).shape == (1, 512)


def test_icosphere_template():
    import trimesh

    v, f = icosphere(3)
    assert v.shape == (642, 3) and f.shape == (1280, 3)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0)
    m = trimesh.Trimesh(v, f, process=False)
    assert m.is_watertight and m.volume > 0


def test_graph_convolution_neighbourhood_and_history():
    torch.manual_seed(0)
    g = AttentionGuidedGraphConv(50, out_size=32, heads=3, node_features=8)
    v = torch.randn(2, 50, 3) * 0.1
    alpha = g.attention(v)
    assert alpha.shape == (2, 3, 50, 50)
    np.testing.assert_allclose(alpha.sum(-1).detach().numpy(), 1.0, atol=1e-5)
    assert (torch.diagonal(alpha, dim1=-2, dim2=-1) > 0).all()  # every node keeps itself
    phi, h = g(v, None)
    phi2, h2 = g(v, h)
    assert phi.shape == (2, 32) and h.shape == (2, 50, 8) and not torch.allclose(phi, phi2)  # history matters
    lit = AttentionGuidedGraphConv(50, out_size=32, neighbourhood="literal", aggregate="positions")
    a = lit.attention(v)
    assert (torch.diagonal(a, dim1=-2, dim2=-1) > 0).all() and lit(v, None)[1].shape == (2, 50, 3)


def test_associative_loss_by_hand():
    # B = 2, orthogonal features of norm 3: M = diag(9, 9), P = row-softmax(M).
    ph = torch.tensor([[3.0, 0.0], [0.0, 3.0]])
    po = torch.zeros(2, 2)
    p = math.exp(9) / (math.exp(9) + 1)
    P = np.array([[p, 1 - p], [1 - p, p]])
    PP = P @ P
    U = np.eye(2) / 4
    expected = ((U - PP) ** 2).sum()
    assert float(associative_loss(ph, po, classes=4)) == pytest.approx(expected, rel=1e-6)


def _batch(outs_dir, n=4, crop=64):
    from hodata.stream import LoaderConfig, make_loader

    from hodata.stream import to_device

    loader = make_loader(LoaderConfig(dirs=[outs_dir], batch_size=n, num_workers=0, crop_size=crop,
                                      epoch_batches=1, shuffle_buffer=8, augment=False))
    return to_device(next(iter(loader)), "cpu")


def test_forward_shapes_and_overfitting(mano_right, minus_val):
    torch.manual_seed(0)
    cfg = ModelConfig(node_features=4, object_classes=20)
    net = CollaborativeNet(mano_right, cfg)
    batch = _batch(minus_val)
    out = net(batch["image"])
    assert out["hand"]["verts"].shape == (4, 778, 3) and out["hand"]["joints"].shape == (4, 21, 3)
    assert out["obj"]["verts"].shape == (4, 642, 3) and out["phi_hand"].shape == (4, 512)
    torch.testing.assert_close(out["hand"]["joints"][:, 0], torch.zeros(4, 3))  # root-relative
    opt = torch.optim.Adam(net.parameters(), 1e-4)  # the paper's learning rate
    losses = []
    for _ in range(10):  # measured: 251k -> 31k mm² in 10 steps (halved by the third)
        loss, terms = total_loss(net(batch["image"]), batch, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0], (losses[0], losses[-1])
    base = CollaborativeNet(mano_right, ModelConfig(use_agcn=False))
    assert base(batch["image"])["phi_hand"] is None


def test_checkpoint_resumes_to_the_identical_next_loss(minus_val, tmp_path, monkeypatch):
    import sys

    from hodata.model.train import train

    def cfg(out, max_steps, workers=0, **kw):
        return {"name": "t", "out": str(out), "seed": 0, "mano_dir": "synthetic", "train": [str(minus_val)],
                "model": {"node_features": 4, "object_classes": 20},
                "loader": {"batch_size": 4, "num_workers": workers, "crop_size": 64, "epoch_batches": 3},
                "bn_recalibration_batches": 2,  # the statistics, not their count, are tested elsewhere
                "stages": [{"epochs": 2, "lr": 1e-4}], "max_steps": max_steps, "log_every": 1, **kw}

    # which checkpoints a run writes, at which step (each is ~0.25 GB: only the run that tests
    # checkpoint_every writes the periodic ones)
    module = sys.modules[train.__module__]
    saved, save = [], module.save_checkpoint

    def recorded_save(path, net, opt, state, c):
        saved.append((path.parent.name, path.name, state["step"]))
        save(path, net, opt, state, c)

    monkeypatch.setattr(module, "save_checkpoint", recorded_save)
    with pytest.warns(UserWarning):
        full = train(cfg(tmp_path / "full", 5), progress=False)["log"]
        train(cfg(tmp_path / "part", 4, checkpoint_every=2), progress=False)  # stops after step 4 (inside epoch 2)
        # every 2 steps (2, 4), at the end of epoch 1 (step 3), and final.pt and last.pt at the end
        # (statistics recalibrated); the cut inside epoch 2 adds none of its own
        assert [(n, k) for d, n, k in saved if d == "part"] == [("last.pt", 2), ("last.pt", 3), ("last.pt", 4),
                                                               ("final.pt", 4), ("last.pt", 4)]
        assert [(n, k) for d, n, k in saved if d == "full"] == [("last.pt", 3), ("final.pt", 5), ("last.pt", 5)]
        state = torch.load(tmp_path / "part" / "last.pt", weights_only=True)["state"]["loader"]
        # the loader's place after 4 batches of 4 (one rank): 16 places into pass 0, or into pass 1
        # when a pass holds fewer than 5 batches; the epoch of 3 batches is 1 batch in
        per_pass = state["pass_size"] // 4
        assert (state["pass"], state["place"], state["in_epoch"]) == (4 // per_pass, 4 % per_pass * 4, 1)
        # resumed with another worker count: the same batches, so the same next loss
        resumed = train(cfg(tmp_path / "part", 5, workers=1), progress=False)["log"]
    assert [r["step"] for r in full] == [1, 2, 3, 4, 5]
    assert resumed[-1]["step"] == 5
    assert resumed[-1]["loss"] == pytest.approx(full[-1]["loss"], rel=1e-6)
    assert (tmp_path / "full" / "loss.png").is_file() and (tmp_path / "full" / "log.csv").is_file()


def test_pipeline_runner_skips_done_stages(tmp_path):
    recipe = tmp_path / "r.yaml"
    recipe.write_text(yaml.safe_dump({"name": "t", "vars": {"OUT": str(tmp_path / "o")}, "stages": [
        {"name": "gen", "hodata": ["generate", "ho3d", "--out", "${OUT}/HO3D", "--frames", "1"],
         "done_when": ["${OUT}/HO3D/train.txt"]},
        {"name": "convert", "hodata": ["convert", "--dataset", "ho3d", "--root", "${OUT}/HO3D", "--split", "evaluation",
                                       "--out", "${OUT}/ev", "--no-progress"], "done_when": ["${OUT}/ev/manifest.json"]},
        {"name": "verify", "hodata": ["verify", "${OUT}/ev"]}]}))
    p = run_hodata("pipeline", "run", recipe, "--dry-run", check=0)  # nothing runs, and it says so
    assert "3 stage(s) would run" in p.stdout and "complete" not in p.stdout and not (tmp_path / "o").exists()
    p = run_hodata("pipeline", "run", recipe, check=0)
    assert "gen: finished" in p.stdout and "convert: finished" in p.stdout and "t: complete" in p.stdout
    p = run_hodata("pipeline", "run", recipe, check=0)
    assert "gen: done, skipped" in p.stdout and "convert: done, skipped" in p.stdout and "verify: finished" in p.stdout
    assert json.loads((tmp_path / "o" / "ev" / "manifest.json").read_text())["counts"]["written"] == 2  # 2 evaluation sequences x 1 frame
    bad = tmp_path / "bad.yaml"
    bad.write_text("stages: [{name: x, hodata: [verify, '${NOPE}']}]\n")
    assert "NOPE" in run_hodata("pipeline", "run", bad, check=2).stderr



def test_recipe_paths_resolve_against_the_recipe_folder(tmp_path, monkeypatch):
    """A recipe's relative paths mean its own folder from wherever it runs; a 'paths:' variable
    given with --set is relative to the folder it was typed in; 'vars:' are substituted as written."""
    from hodata import pipeline

    recipes, elsewhere = tmp_path / "recipes", tmp_path / "elsewhere"
    recipes.mkdir(), elsewhere.mkdir()
    write = "import pathlib, sys; pathlib.Path(sys.argv[1]).mkdir(parents=True); pathlib.Path(sys.argv[1], 'f').write_text(sys.argv[2])"
    (recipes / "r.yaml").write_text(yaml.safe_dump({"vars": {"TAG": "t1"}, "paths": {"OUT": "out", "EMPTY": ""}, "stages": [
        {"name": "a", "python": ["-c", write, "${OUT}/a", "${TAG}${EMPTY}"], "done_when": ["${OUT}/a/f"]},
        {"name": "b", "python": ["-c", write, "literal/b", "${CWD}"], "done_when": ["literal/b/f"]}]}))
    monkeypatch.chdir(elsewhere)
    assert pipeline.run("../recipes/r.yaml") == 0
    assert (recipes / "out" / "a" / "f").read_text() == "t1"          # the default, under the recipe's folder
    assert (recipes / "literal" / "b" / "f").read_text() == str(elsewhere)  # the stage ran there; CWD is ours
    assert not any(elsewhere.iterdir())
    assert pipeline.run("../recipes/r.yaml") == 0                      # done_when is read there too: no rerun
    assert pipeline.run("../recipes/r.yaml", {"OUT": "mine", "TAG": "x/y"}, only=["a"]) == 0
    assert (elsewhere / "mine" / "a" / "f").read_text() == "x/y"       # --set path: ours; --set var: as written
    monkeypatch.setenv("OUT", "env")
    assert pipeline.load("../recipes/r.yaml")["vars"]["OUT"] == str(elsewhere / "env")
    (recipes / "bad.yaml").write_text("vars: {A: 1}\npaths: {A: x}\nstages: []\n")
    with pytest.raises(Exception, match="both"):
        pipeline.load(recipes / "bad.yaml")

def _ddp_train(rank, world, port, cfg):
    import os

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    import warnings

    warnings.simplefilter("ignore")
    from hodata.model.train import train

    res = train(cfg, progress=False)
    (__import__("pathlib").Path(cfg["out"]) / f"rank{rank}.json").write_text(
        json.dumps({"steps": res["state"]["step"], "stage": res["state"]["stage"]}))
    torch.distributed.destroy_process_group()


def test_trainer_under_ddp_with_a_frozen_stage(minus_val, tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = {"name": "ddp", "out": str(tmp_path / "run"), "seed": 0, "mano_dir": "synthetic", "train": [str(minus_val)],
           "model": {"node_features": 4, "object_classes": 20},
           "loader": {"batch_size": 2, "num_workers": 0, "crop_size": 64, "shuffle_buffer": 8, "epoch_batches": 2},
           "bn_recalibration_batches": 2,  # the statistics, not their count, are tested elsewhere
           "stages": [{"epochs": 1, "lr": 1e-4}, {"epochs": 1, "lr": 1e-5, "freeze_encoders": True}]}
    torch.multiprocessing.spawn(_ddp_train, args=(2, port, cfg), nprocs=2, join=True)
    r = [json.loads((tmp_path / "run" / f"rank{k}.json").read_text()) for k in (0, 1)]
    assert r[0] == r[1] == {"steps": 4, "stage": 2}
    assert (tmp_path / "run" / "final.pt").is_file()


def test_scores_by_hand():
    from hodata.model.scoring import score

    gt = np.zeros((3, 21, 3))
    pred = gt.copy()
    pred[0, :, 0] = 0.010   # 10 mm everywhere on sample 0
    pred[1, :, 1] = 0.030   # 30 mm on sample 1; sample 2 is unannotated and must not count
    pred[2] = 1.0
    p = {"keys": ["a", "b", "c"], "joints": pred, "gt_joints": gt, "has_hand3d": np.array([1, 1, 0]),
         "chamfer_sq_mm2": np.array([4.0, 6.0]), "chamfer_mm": np.array([2.0, 2.5]),
         "penetration_m": np.array([]), "intersection_m3": np.array([])}
    s = score(p)
    assert s["hand_error_mm"] == pytest.approx(20.0) and s["hand_samples"] == 2
    assert s["hand_pck_20mm"] == 0.5  # 10 mm <= 20, 30 mm > 20
    assert s["object_chamfer_mm2"] == 5.0 and s["object_chamfer_mm"] == 2.25
    assert "penetration_depth_mm" not in s

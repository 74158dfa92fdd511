"""The collaborative exchange in eval mode, the associative loss's gradient, mirrored
predictions scored by an oracle, frozen BatchNorm, evaluation under DDP, checkpoint safety and
the ablation's layers."""

import json
import os
import socket
import subprocess
import sys
import warnings
from types import SimpleNamespace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from helpers import run_hodata  # noqa: E402
from hodata.stream import LoaderConfig, make_loader, to_device  # noqa: E402
from hodata.model.config import ModelConfig  # noqa: E402
from hodata.model.losses import association_matrix, associative_loss, hand_losses, object_loss, total_loss  # noqa: E402
from hodata.model.network import CollaborativeNet  # noqa: E402


@pytest.fixture(scope="module")
def fixed_batch(minus_val):
    loader = make_loader(LoaderConfig(dirs=[minus_val], mode="eval", batch_size=4, num_workers=0, crop_size=64))
    return to_device(next(iter(loader)), "cpu")


def test_the_associative_loss_has_a_gradient_at_initialisation(mano_right, fixed_batch):
    # Both gates open (the shipped hand gate starts at 0, and the hand's regressors at the mean
    # hand: the messages then get no reconstruction gradient at the first step, nor L_asso a weight)
    torch.manual_seed(0)
    cfg = ModelConfig(object_classes=20, hand_message_gate_init=None)
    net = CollaborativeNet(mano_right, cfg).train()
    out = net(fixed_batch["image"])
    phis = [out["phi_hand"], out["phi_obj"]]
    h = hand_losses(out["hand"], fixed_batch)
    rec = h["hand_joints"] + h["hand_verts"] + object_loss(out["obj"], fixed_batch)
    g_rec = torch.autograd.grad(rec, phis, retain_graph=True)
    P = association_matrix(*phis, cfg.asso_temperature)
    asso = cfg.loss_weights["asso"] * associative_loss(None, None, cfg.object_classes, P=P)
    g_asso = torch.autograd.grad(asso, phis)
    norm = lambda gs: float(sum((g ** 2).sum() for g in gs).sqrt())  # noqa: E731
    assert norm(g_rec) > 0 and norm(g_asso) >= 1e-3 * norm(g_rec), (norm(g_asso), norm(g_rec))
    assert float(P.detach().max(1).values.mean()) < 0.95  # not saturated
    # The literal form (raw dot products of 1024-d messages) saturates: that is what the temperature fixes.
    raw = association_matrix(phis[0].detach() * 10, phis[1].detach() * 10, None)
    assert float(raw.max(1).values.min()) > 0.999


def test_associative_loss_with_temperature_by_hand():
    ph = torch.tensor([[3.0, 0.0], [0.0, 1.0]])
    po = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
    # unit rows: (1, 0, 0, 0) and (0, 1, 1, 0) / sqrt 2 -> cosine 0; M = diag(1, 1) / 0.5
    p = np.exp(2) / (np.exp(2) + 1)
    P = np.array([[p, 1 - p], [1 - p, p]])
    expected = ((np.eye(2) / 3 - P @ P) ** 2).sum()
    got = associative_loss(ph, po, classes=3, temperature=0.5)
    assert float(got) == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("exchange", ["gcn", "spiral", "naive"])
def test_ablation_layers_run_and_learn(mano_right, fixed_batch, exchange):
    # The shipped gates: the hand's starts at 0 and the hand's regressors at the mean hand, so at
    # the first step only that gate learns; from the second every message layer does.
    torch.manual_seed(0)
    cfg = ModelConfig(object_classes=20, node_features=4, exchange=exchange)
    net = CollaborativeNet(mano_right, cfg)
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], 1e-3)
    for _ in range(2):
        out = net(fixed_batch["image"])
        assert out["phi_hand"].shape == (4, 512) and out["obj"]["verts"].shape == (4, 642, 3)
        loss, _ = total_loss(out, fixed_batch, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(net.gate_hand) != 0.0
    for layer in (net.gconv_hand, net.gconv_obj):
        first = layer.head.fc if exchange != "naive" else layer.mlp[0]
        assert first.weight.grad.abs().sum() > 0


def test_spiral_sequences_are_local_rings():
    from hodata.model.agcn import spiral_sequences
    from hodata.model.icosphere import icosphere

    v, f = icosphere(1)  # 42 vertices: 12 of valence 5, 30 of valence 6
    seq = spiral_sequences(f, len(v), 7)
    assert (seq[:, 0] == np.arange(len(v))).all()
    nbrs = [set() for _ in v]
    for a, b, c in f:
        nbrs[a] |= {b, c}
        nbrs[b] |= {a, c}
        nbrs[c] |= {a, b}
    for i in range(len(v)):
        ring = seq[i, 1:1 + len(nbrs[i])]
        assert set(ring) == nbrs[i]  # the 1-ring comes first, complete
        # walked in rotational order: consecutive ring vertices are neighbours of each other
        assert all(ring[k + 1] in nbrs[ring[k]] for k in range(len(ring) - 1))


def test_frozen_stage_keeps_encoder_batchnorm_statistics(minus_val, tmp_path):
    from hodata.model.train import train

    cfg = {"name": "f", "out": str(tmp_path / "run"), "seed": 0, "mano_dir": "synthetic", "train": [str(minus_val)],
           "model": {"node_features": 4, "object_classes": 20}, "log_every": 1,
           "loader": {"batch_size": 2, "num_workers": 0, "crop_size": 64, "shuffle_buffer": 8, "epoch_batches": 2},
           "bn_recalibration_batches": 2,  # the statistics, not their count, are tested elsewhere
           "stages": [{"epochs": 1, "lr": 1e-4}]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        train(cfg, progress=False)
        first = torch.load(tmp_path / "run" / "final.pt", weights_only=True)["model"]
        cfg2 = {**cfg, "out": str(tmp_path / "run2"), "init_from": str(tmp_path / "run" / "final.pt"),
                "stages": [{"epochs": 1, "lr": 1e-4, "freeze_encoders": True}]}
        train(cfg2, progress=False)
    second = torch.load(tmp_path / "run2" / "final.pt", weights_only=True)["model"]
    enc = [k for k in first if k.startswith("enc_") and ("running_mean" in k or "running_var" in k)]
    dec = [k for k in first if k.startswith("ome.") and "running_mean" in k]
    assert enc and all(torch.equal(first[k], second[k]) for k in enc)  # frozen: eval-mode BN
    assert any(not torch.equal(first[k], second[k]) for k in dec)     # the decoder still trains
    log = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert {"asso", "asso_row_max", "asso_entropy", "samples_per_s", "data_wait_share"} <= set(log[0])
    assert len({r["asso"] for r in log}) == len(log) > 1  # the logged L_asso moves from step to step


class GroundTruthOracle(torch.nn.Module):
    """A 'network' that returns the loader's own ground truth for each image it is shown."""

    def __init__(self, loader, faces_hand, faces_obj):
        super().__init__()
        self.table = {}
        for b in loader:
            b = to_device(b, "cpu")
            for k in range(len(b["key"])):
                rel = (b["hand_verts"][k] - b["root3d"][k]) if b["has_hand_verts"][k] else torch.zeros(778, 3)
                obj = (b["obj_points"][k] - b["root3d"][k])
                self.table[b["image"][k].numpy().tobytes()] = (b["joints3d_rel"][k], rel, obj[torch.arange(642) % 600])
        self.hme = SimpleNamespace(mano=SimpleNamespace(faces=torch.as_tensor(faces_hand)))
        self.ome = SimpleNamespace(faces=torch.as_tensor(faces_obj))

    def forward(self, image):
        rows = [self.table[x.numpy().tobytes()] for x in image]
        return {"hand": {"joints": torch.stack([r[0] for r in rows]), "verts": torch.stack([r[1] for r in rows])},
                "obj": {"verts": torch.stack([r[2] for r in rows])}, "phi_hand": None, "phi_obj": None}


def test_an_oracle_scores_zero_in_the_dexycb_evaluator_with_both_hands(dex_tree, mano_right, tmp_path):
    from hodata.model.evaluate import evaluate_network
    from hodata.model.icosphere import icosphere
    from hodata.model.train import make_loader as train_loader

    out = tmp_path / "s0val"
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", out,
               "--no-progress", check=0)
    import pyarrow.parquet as pq

    sides = pq.read_table(out / "index.parquet", columns=["side"]).column("side").to_pylist()
    assert {"left", "right"} <= set(sides)
    cfg = {"loader": {"batch_size": 8, "num_workers": 0, "crop_size": 64}, "seed": 0}
    loader = train_loader(cfg, [out], "eval")
    assert loader.cfg.flip_left  # training's eval loader mirrors left hands: the case to undo
    oracle = GroundTruthOracle(loader, mano_right.faces, icosphere(3)[1])
    scores = evaluate_network(oracle, cfg, out, tmp_path / "eval", device="cpu")
    assert scores["hand_error_mm"] == pytest.approx(0.0, abs=1e-6)
    # the object too: root-relative predictions against root-relative points (camera-frame points
    # would put the root's ~0.5 m in every distance)
    assert scores["object_samples"] > 0 and scores["object_chamfer_mm2"] == pytest.approx(0.0, abs=1e-6)
    p = run_hodata("eval", "dexycb", "--results", tmp_path / "eval" / "dexycb_results.txt", "--split-dir", out,
                   "--out", tmp_path / "hpe", check=0)
    res = json.loads((tmp_path / "hpe" / "dexycb_hpe.json").read_text())
    for k in ("absolute_mpjpe_mm", "root_relative_mpjpe_mm", "procrustes_mpjpe_mm"):
        assert res[k] < 1e-3, (k, res[k], p.stdout)
    pred = np.load(tmp_path / "eval" / "predictions.npz")
    flipped = dict(zip(pred["keys"], pred["flipped"]))
    side = dict(zip(pq.read_table(out / "index.parquet", columns=["key"]).column("key").to_pylist(), sides))
    assert all(flipped[k] == (side[k] == "left") for k in flipped)
    assert scores["absolute_uses_gt_root"] is True and (tmp_path / "eval" / "pck.png").is_file()


def test_a_crafted_checkpoint_runs_nothing(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    code = ("import torch, os\n"
            "class E:\n"
            f"    def __reduce__(self): return (os.system, ('touch {marker}',))\n"
            f"torch.save({{'model': E()}}, {str(evil)!r})\n")
    subprocess.run([sys.executable, "-c", code], check=True)
    from hodata.model.checkpoint import CheckpointError, load_checkpoint

    with pytest.raises(CheckpointError, match="refused"):
        load_checkpoint(evil)
    p = subprocess.run([sys.executable, "-m", "hodata.model.evaluate", "--checkpoint", evil, "--data", tmp_path,
                        "--out", tmp_path / "o"], capture_output=True, text=True)
    assert p.returncode != 0 and "refused" in p.stderr and "Traceback" not in p.stderr
    assert not marker.exists()


def test_unknown_training_config_keys_are_refused(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    from hodata.model.train import main

    for k, (text, word) in enumerate((("loader: {crop_scal: 2.0}\n", "crop_scale"), ("lerning_rate: 1\n", None),
                                      ("model: {iteration: 2}\n", "iterations"),
                                      ("stages: [{epochs: 1, lr: 1.0, freeze: true}]\n", "freeze_encoders"))):
        cfg.write_text("name: t\nout: " + str(tmp_path / "o") + "\n" + text)
        if k == 0:  # the command line itself, once; the other cases in this process (the same main)
            p = subprocess.run([sys.executable, "-m", "hodata.model.train", "--config", cfg], capture_output=True,
                               text=True)
            rc, err = p.returncode, p.stderr
        else:
            capsys.readouterr()
            rc, err = main(["--config", str(cfg)]), capsys.readouterr().err
        assert rc == 2 and "Traceback" not in err, err
        assert "unknown key" in err and (word is None or word in err), err


def test_real_data_config_needs_imagenet_weights(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"name: t\nout: {tmp_path / 'o'}\nmano_dir: synthetic\ntrain: []\nrequire_backbone_weights: true\n")
    p = subprocess.run([sys.executable, "-m", "hodata.model.train", "--config", cfg], capture_output=True, text=True)
    assert p.returncode == 2 and "resnet18-f37072fd" in p.stderr and "Traceback" not in p.stderr, p.stderr


@pytest.mark.parametrize("text, words", [
    ("loader: {batch_size: '4'}\n", "loader.batch_size"), ("stages: [{epochs: 1, lr: fast}]\n", "lr"),
    ("train: /data/obman-train\n", "config train"), ("model: {exchange: agcnn}\n", "did you mean 'agcn'"),
    ("model: {iterations: 2.5}\n", "model.iterations"), ("max_steps: ten\n", "max_steps"),
    ("loader: {flip_left: 1}\n", "flip_left")])
def test_training_config_values_of_the_wrong_type_or_word_are_one_line(tmp_path, capsys, text, words):
    from hodata.model.train import main

    cfg = tmp_path / "c.yaml"
    base = {"name": "t", "out": str(tmp_path / "o"), "mano_dir": "synthetic", "train": "[]"}
    key = text.split(":")[0]
    cfg.write_text("".join(f"{k}: {v}\n" for k, v in base.items() if k != key) + text)
    assert main(["--config", str(cfg)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and lines[0].startswith("hodata.model.train: error:"), lines


def test_training_config_without_out_or_train_is_one_line(tmp_path, capsys):
    from hodata.model.train import main

    cfg = tmp_path / "c.yaml"
    for text, key in (("name: t\ntrain: []\n", "out"), (f"name: t\nout: {tmp_path / 'o'}\n", "train")):
        cfg.write_text(text)
        assert main(["--config", str(cfg)]) == 2
        err = capsys.readouterr().err
        assert f"config {key}: required" in err and len(err.strip().splitlines()) == 1, err


def _tiny_run(data, run, steps: int):
    """A run folder with a final.pt of a small model trained ``steps`` steps on ``data``."""
    from hodata.model.train import train

    cfg = {"name": "e", "out": str(run), "seed": 0, "mano_dir": "synthetic", "train": [str(data)],
           "model": {"node_features": 4, "object_classes": 20}, "max_steps": steps,
           "loader": {"batch_size": 2, "num_workers": 0, "crop_size": 32, "shuffle_buffer": 4},
           "bn_recalibration_batches": 2,  # the statistics, not their count, are tested elsewhere
           "stages": [{"epochs": 1, "lr": 1e-4}]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        train(cfg, progress=False)
    return run


def test_evaluate_usage_errors_are_one_line(minus_val, tmp_path, capsys):
    """A checkpoint whose weights do not fit its model, or an unknown model key, is exit 2 with one
    line; so is a missing MANO folder."""
    from hodata.model.evaluate import main as evaluate_main

    run = _tiny_run(minus_val, tmp_path / "run", steps=1)
    ck = torch.load(run / "final.pt", weights_only=True)
    bad_shape = dict(ck, model={**ck["model"], "hme.pose.weight": torch.zeros(3, 3)})
    bad_key = dict(ck, model_config={**ck["model_config"], "no_such_option": 1})
    no_mano = dict(ck, config={**ck["config"], "mano_dir": str(tmp_path / "nowhere")})
    for name, content, words in (("shape.pt", bad_shape, "do not fit"), ("key.pt", bad_key, "no_such_option"),
                                 ("mano.pt", no_mano, "MANO_RIGHT.pkl")):
        torch.save(content, tmp_path / name)
        args = ["--checkpoint", str(tmp_path / name), "--data", str(minus_val), "--out", str(tmp_path / "o"),
                "--workers", "0"]
        if name == "shape.pt":  # the command line itself, once; the other cases in this process
            p = subprocess.run([sys.executable, "-m", "hodata.model.evaluate", *args], capture_output=True, text=True)
            rc, err = p.returncode, p.stderr
        else:
            capsys.readouterr()
            rc, err = evaluate_main(args), capsys.readouterr().err
        assert rc == 2 and "Traceback" not in err, err
        assert words in err.strip().splitlines()[-1], err


def test_torchrun_evaluation_scores_every_sample_once_and_writes_once(minus_val, tmp_path):
    """``torchrun --nproc_per_node 2 -m hodata.model.evaluate`` (2 gloo processes) against one
    process: the same samples, once each, in the same files, with the same scores."""
    run = _tiny_run(minus_val, tmp_path / "run", steps=2)
    args = ["-m", "hodata.model.evaluate", "--checkpoint", str(run / "final.pt"), "--data", str(minus_val),
            "--workers", "0", "--batch-size", "3", "--device", "cpu"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    one = subprocess.run([sys.executable, *args, "--out", str(tmp_path / "one")], capture_output=True, text=True, env=env)
    assert one.returncode == 0, one.stderr
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
                          str(_free_port()), *args, "--out", str(tmp_path / "two")], capture_output=True, text=True, env=env)
    assert two.returncode == 0, two.stderr
    import pyarrow.parquet as pq

    index = pq.read_table(minus_val / "index.parquet", columns=["key"]).column("key").to_pylist()
    s1, s2 = (json.loads((tmp_path / d / "scores.json").read_text()) for d in ("one", "two"))
    p1, p2 = (np.load(tmp_path / d / "predictions.npz") for d in ("one", "two"))
    assert list(p2["keys"]) == list(p1["keys"]) == index
    assert s1["samples"] == s2["samples"] == len(index)
    assert s2["hand_error_mm"] == pytest.approx(s1["hand_error_mm"], rel=1e-5)
    assert s2["object_chamfer_mm2"] == pytest.approx(s1["object_chamfer_mm2"], rel=1e-5)
    assert two.stdout.count('"hand_error_mm"') == 1  # one summary line, from rank 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_more_iterations_change_the_output(mano_right, fixed_batch):
    """With messages added to the current features (r^{t+1} = r^t + γφ^t), P = 1, 2 and 3 give
    different meshes (the first implementation's P = 2, 3, 4 gave identical step-1 losses). At
    initialisation the hand's history still settles after two rounds (‖h^{t+1} − h^t‖∞ ~ 1e-5,
    then 5e-7); trained, it does not (test_a_trained_exchange_keeps_moving_past_two_rounds)."""
    outs = {}
    for P in (1, 2, 3):
        torch.manual_seed(0)
        cfg = ModelConfig(object_classes=20, iterations=P, exchange_gate_init=0.5, hand_message_gate_init=None)
        n = CollaborativeNet(mano_right, cfg).eval()
        with torch.no_grad():
            outs[P] = n(fixed_batch["image"])["obj"]["verts"]
    d12, d23 = float((outs[1] - outs[2]).abs().max()), float((outs[2] - outs[3]).abs().max())
    assert d12 > 1e-4 and d23 > 1e-6, (d12, d23)


def test_fast_attention_equals_the_dense_neighbourhood():
    """The suffix-sum aggregation of the "sigmoid" neighbourhood against the N x N masked softmax,
    values and gradients, in float64, at several thresholds and logit scales."""
    import math

    from hodata.model.agcn import AttentionGuidedGraphConv, threshold_softmax_aggregate

    torch.manual_seed(0)
    for thr in (0.5, 0.7, 0.95):
        for scale in (0.05, 1.0, 20.0):
            g = AttentionGuidedGraphConv(200, node_features=8, threshold=thr).double()
            v = (torch.randn(3, 200, 3, dtype=torch.float64) * scale).requires_grad_(True)
            x = g.W(v).view(3, 200, g.heads, g.F).permute(0, 2, 1, 3)
            dense = g.attention(v) @ x
            src, dst, _ = g.logits(v)
            fast = threshold_softmax_aggregate(src, dst, x, math.log(thr / (1 - thr)))
            assert float((dense - fast).abs().max()) <= 1e-12 * max(1.0, float(dense.abs().max()))
            gd = torch.autograd.grad((dense ** 2).sum(), [v, g.a_src], retain_graph=True)
            gf = torch.autograd.grad((fast ** 2).sum(), [v, g.a_src])
            for a, b in zip(gd, gf):
                assert float((a - b).abs().max()) <= 1e-9 * max(1.0, float(a.abs().max()))


def test_reconstruction_losses_compare_root_relative_with_root_relative():
    """By hand: targets in the camera frame with the root 0.5 m away; a prediction equal to the
    root-relative targets costs 0, one equal to the camera-frame targets costs |root|² (mm²)."""
    g = torch.Generator().manual_seed(0)
    root = torch.tensor([[0.1, -0.05, 0.5]])
    joints_rel = torch.randn(1, 21, 3, generator=g) * 0.03
    joints_rel[:, 0] = 0
    verts = root[:, None] + torch.randn(1, 778, 3, generator=g) * 0.04
    points = root[:, None] + torch.randn(1, 600, 3, generator=g) * 0.05
    one = torch.ones(1)
    batch = {"joints3d_rel": joints_rel, "hand_verts": verts, "root3d": root, "obj_points": points,
             "has_hand3d": one, "has_hand_verts": one, "has_root3d": one, "has_obj_points": one}
    exact = hand_losses({"joints": joints_rel, "verts": verts - root[:, None]}, batch)
    assert float(exact["hand_joints"]) == pytest.approx(0, abs=1e-9) and float(exact["hand_verts"]) == pytest.approx(0, abs=1e-6)
    assert float(object_loss({"verts": points - root[:, None]}, batch)) == pytest.approx(0, abs=1e-2)  # cdist rounding
    shifted = hand_losses({"joints": joints_rel, "verts": verts}, batch)
    r2 = float((root * 1000).pow(2).sum())  # every vertex off by the root: |root|² in mm²
    assert float(shifted["hand_verts"]) == pytest.approx(r2, rel=1e-5)


def test_batchnorm_recalibration_is_the_exact_average_over_its_batches():
    """Precise BN, by hand: after recalibration over three batches a BatchNorm layer's running
    mean is the mean of the three batch means and its running variance the mean of the three
    biased batch variances (what training normalises with), whatever the statistics were before;
    a frozen encoder keeps its own; eval mode then reproduces train mode on a single batch."""
    from hodata.model.train import recalibrate_batchnorm

    class Tiny(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.enc = torch.nn.BatchNorm1d(3)
            self.head = torch.nn.BatchNorm1d(3)

        def encoders(self):
            return [self.enc]

        def forward(self, image):
            x = image.flatten(1)[:, :3]
            return self.head(self.enc(x) * 2.0 + 1.0)

    g = torch.Generator().manual_seed(0)
    batches = [{"image": torch.randn(5, 3, 1, 1, generator=g) * (k + 1) + k} for k in range(3)]
    net = Tiny()
    net.enc.running_mean.fill_(7.0)
    net.head.running_mean.fill_(7.0)
    assert recalibrate_batchnorm(net, batches, "cpu", freeze_encoders=True) == 3
    assert torch.all(net.enc.running_mean == 7.0)  # frozen: untouched
    feats = []
    for b in batches:  # the head's inputs, with the encoder in eval mode (frozen) as recalibration ran it
        x = b["image"].flatten(1)[:, :3]
        feats.append((x - 7.0) / torch.sqrt(net.enc.running_var + net.enc.eps) * 2.0 + 1.0)
    mean = torch.stack([f.mean(0) for f in feats]).mean(0)
    var = torch.stack([f.var(0, unbiased=False) for f in feats]).mean(0)
    torch.testing.assert_close(net.head.running_mean, mean, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(net.head.running_var, var, rtol=1e-5, atol=1e-6)
    # a layer that runs twice a forward pass (as the object decoder does in every iteration of
    # the exchange) averages over its calls, not over the batches
    class Twice(Tiny):
        def forward(self, image):
            x = image.flatten(1)[:, :3]
            return self.head(self.head(x) * 3.0)

    twice = Twice()
    recalibrate_batchnorm(twice, batches, "cpu")
    calls = []
    for b in batches:
        x = b["image"].flatten(1)[:, :3]
        first = (x - x.mean(0)) / torch.sqrt(x.var(0, unbiased=False) + twice.head.eps) * 3.0
        calls += [x, first]
    torch.testing.assert_close(twice.head.running_mean, torch.stack([c.mean(0) for c in calls]).mean(0))
    torch.testing.assert_close(twice.head.running_var, torch.stack([c.var(0, unbiased=False) for c in calls]).mean(0))
    # one batch: eval mode after recalibration computes exactly what train mode computes
    recalibrate_batchnorm(net, batches[:1], "cpu")
    image = batches[0]["image"]
    torch.testing.assert_close(net.eval()(image), net.train()(image), rtol=1e-5, atol=1e-6)


def test_after_recalibration_eval_mode_computes_what_train_mode_computes(mano_right, fixed_batch):
    """The shipped model (P = 2): recalibrated on one batch, eval mode gives train mode's outputs
    on it — every BatchNorm layer, the object decoder's of each iteration included, has the
    statistics that batch gave it."""
    import copy

    from hodata.model.train import recalibrate_batchnorm

    torch.manual_seed(0)
    net = CollaborativeNet(mano_right, ModelConfig(object_classes=20, exchange_gate_init=0.5,
                                                   hand_message_gate_init=None))
    with torch.no_grad():
        net.hme.pose.weight.normal_(0.0, 1e-3)  # a hand that depends on its features
        train_out = copy.deepcopy(net).train()(fixed_batch["image"])
    assert len(net.ome.iteration_norms) == 1  # P = 2: one set beyond iteration 0's
    recalibrate_batchnorm(net, [fixed_batch], "cpu")
    with torch.no_grad():
        eval_out = net.eval()(fixed_batch["image"])
    for part in ("hand", "obj"):
        torch.testing.assert_close(eval_out[part]["verts"], train_out[part]["verts"], rtol=1e-4, atol=1e-5)


def test_a_checkpoint_without_per_iteration_statistics_loads_with_the_shared_ones(mano_right):
    torch.manual_seed(0)
    net = CollaborativeNet(mano_right, ModelConfig(object_classes=20))
    old = {k: v for k, v in net.state_dict().items() if "iteration_norms" not in k}
    old["ome.net.1.running_mean"] = torch.full_like(old["ome.net.1.running_mean"], 0.25)
    fresh = CollaborativeNet(mano_right, ModelConfig(object_classes=20))
    fresh.load_state_dict(old)  # strict: every key there
    assert torch.all(fresh.ome.iteration_norms[0][0].running_mean == 0.25)


def _rounds(net, image, rounds: int = 5) -> tuple[list, list]:
    """The documented update rule run for ``rounds`` rounds (train-mode BatchNorm, so rounds past
    the trained P need no statistics of their own): the hand's vertices after each round, and per
    round from the second the largest change of the hand's and the object's history,
    ‖h^{t+1} − h^t‖∞."""
    with torch.no_grad():
        r_h, r_o = net.enc_hand(image), net.enc_obj(image)
        hand, h_h, h_o, hands, changes = net.hme(r_h), None, None, [], []
        for _ in range(rounds):
            phi_h, new_h = net.gconv_hand(hand["verts"], h_h)
            r_o = r_o + net.gate_hand * phi_h
            phi_o, new_o = net.gconv_obj(net.ome(r_o)["verts"], h_o)
            r_h = r_h + net.gate_obj * phi_o
            hand = net.hme(r_h)
            hands.append(hand["verts"])
            if h_h is not None:
                changes.append((float((new_h - h_h).abs().max()), float((new_o - h_o).abs().max())))
            h_h, h_o = new_h, new_o
    return hands, changes


def test_a_trained_exchange_keeps_moving_past_two_rounds(mano_right, fixed_batch):
    """The shipped model after 8 Adam steps on one batch, three seeds: each round up to P = 5
    still changes both histories, by far more than at initialisation (where the hand's history
    settles after two rounds, ‖Δh‖∞ ~ 1e-5: the first implementation's fixed point), and the
    second round moves the hand (P = 2 is not P = 1)."""
    for seed in (0, 1, 2):
        torch.manual_seed(seed)
        cfg = ModelConfig(object_classes=20)
        net = CollaborativeNet(mano_right, cfg).train()
        _, at_init = _rounds(net, fixed_batch["image"])
        opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], 3e-4)
        # 8 steps: measured, the hand's rounds 3-5 then change >= 800x their change at
        # initialisation (20x asserted), the object's >= 2e-3, the second round moves >= 3 mm
        for _ in range(8):
            loss, _ = total_loss(net(fixed_batch["image"]), fixed_batch, cfg)
            opt.zero_grad()
            loss.backward()
            opt.step()
        hands, trained = _rounds(net, fixed_batch["image"])
        moved_mm = float((hands[1] - hands[0]).norm(dim=-1).mean()) * 1000
        for (hand, obj), (hand0, _) in zip(trained[1:], at_init[1:]):  # rounds 3, 4 and 5
            assert hand > max(1e-3, 20 * hand0) and obj > 1e-3, (seed, trained, at_init)
        assert moved_mm > 0.01, (seed, moved_mm)

"""Each training-config key changes what it says it changes, in short in-process runs on the
DexYCB⁻ test output (64 px, no exchange where the key does not concern it, a few steps)."""

import json
import warnings

import pytest

torch = pytest.importorskip("torch")


def _cfg(minus_val, out, **kw):
    cfg = {"name": "opt", "out": str(out), "seed": 0, "mano_dir": "synthetic", "train": [str(minus_val)],
           "model": {"exchange": "none", "object_classes": 20},
           "loader": {"batch_size": 2, "num_workers": 0, "crop_size": 64, "epoch_batches": 3, "augment": False},
           "bn_recalibration_batches": 1, "stages": [{"epochs": 1, "lr": 1e-3}], "log_every": 1}
    cfg.update(kw)
    return cfg


def _train(cfg):
    from hodata.model.train import train

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return train(cfg, progress=False)


@pytest.fixture(scope="module")
def baseline(minus_val, tmp_path_factory):
    """One run of the plain configuration, the reference of several tests below."""
    run = tmp_path_factory.mktemp("baseline") / "run"
    return {"run": run, "result": _train(_cfg(minus_val, run))}


def _weights(run):
    return torch.load(run / "final.pt", weights_only=True)["model"]


def _log(run, name="log.jsonl"):
    return [json.loads(x) for x in (run / name).read_text().splitlines()]


def test_warmup_log_every_max_steps_and_stage_rates(minus_val, tmp_path, capsys):
    res = _train(_cfg(minus_val, tmp_path / "a", warmup_steps=4, max_steps=5,
                      stages=[{"epochs": 1, "lr": 1e-3}, {"epochs": 5, "lr": 2e-4}]))
    lrs = {r["step"]: r["lr"] for r in _log(tmp_path / "a")}
    # linear warm-up over the run's first 4 steps, then each stage's own rate (3 steps an epoch)
    assert lrs == pytest.approx({1: 2.5e-4, 2: 5e-4, 3: 7.5e-4, 4: 2e-4, 5: 2e-4})
    assert res["state"]["step"] == 5 and res["state"]["stage"] == 1
    assert [x.split(":")[0] for x in capsys.readouterr().out.splitlines()] == ["opt"] * 5  # the run's name
    _train(_cfg(minus_val, tmp_path / "b", log_every=2, bn_recalibration_batches=0))
    assert [r["step"] for r in _log(tmp_path / "b")] == [2, 3]  # every 2nd step and the epoch's last


def test_grad_clip_bounds_the_step(minus_val, baseline, tmp_path):
    """Adam normalises gradients, so a clip far below eps (1e-8) leaves almost no update, while
    without a clip the first steps move weights by about the learning rate."""
    from hodata.model.train import build_model

    torch.manual_seed(0)  # as train() does before it builds the network
    net = build_model(_cfg(minus_val, tmp_path / "x"))
    before = {k: v.clone() for k, v in net.state_dict().items()}
    key = "hme.mlp.0.weight"
    _train(_cfg(minus_val, tmp_path / "clip", grad_clip=1e-14))
    free = float((_weights(baseline["run"])[key] - before[key]).abs().max())
    clip = float((_weights(tmp_path / "clip")[key] - before[key]).abs().max())
    assert free > 1e-3 and clip < 1e-5, (free, clip)


def test_seed_and_init_from(minus_val, baseline, tmp_path):
    from hodata.model.train import build_model

    torch.manual_seed(0)
    a = build_model(_cfg(minus_val, tmp_path / "x"))
    torch.manual_seed(1)
    b = build_model(_cfg(minus_val, tmp_path / "x"))
    key = "hme.mlp.0.weight"
    assert not torch.equal(a.state_dict()[key], b.state_dict()[key])
    r0 = baseline["result"]["log"][0]["loss"]
    r1 = _train(_cfg(minus_val, tmp_path / "s1", seed=1, max_steps=1))["log"][0]["loss"]
    assert r0 != r1
    # init_from with a zero learning rate: the weights are the checkpoint's
    _train(_cfg(minus_val, tmp_path / "ft", seed=1, init_from=str(baseline["run"] / "final.pt"), max_steps=1,
                stages=[{"epochs": 1, "lr": 0.0}]))
    torch.testing.assert_close(_weights(tmp_path / "ft")[key], _weights(baseline["run"])[key])


def test_freeze_batchnorm_keeps_every_running_statistic(minus_val, baseline, tmp_path):
    _train(_cfg(minus_val, tmp_path / "fz", freeze_batchnorm=True, max_steps=2))
    fz, tr = _weights(tmp_path / "fz"), _weights(baseline["run"])
    means = [k for k in fz if k.endswith("running_mean")]
    assert means and all(float(fz[k].abs().max()) == 0 for k in means)  # never moved from their initial 0
    assert all(float((fz[k.replace("mean", "var")] - 1).abs().max()) == 0 for k in means)
    assert sum(float(tr[k].abs().max()) > 0 for k in means) == len(means)


def test_eval_every_eval_batches_and_eval_contact(minus_val, tmp_path):
    _train(_cfg(minus_val, tmp_path / "e", eval=[str(minus_val)], eval_every=2, eval_batches=1, eval_contact=True,
                loader={"batch_size": 2, "num_workers": 0, "crop_size": 64, "epoch_batches": 1, "augment": False},
                stages=[{"epochs": 3, "lr": 1e-4}]))
    (row,) = _log(tmp_path / "e", "eval.jsonl")
    assert row["epoch"] == 1                                         # after the 2nd epoch only
    assert row["samples"] == 2                                       # 1 batch of 2
    assert any("penetration" in k for k in row)
    _train(_cfg(minus_val, tmp_path / "n", eval=[str(minus_val)], eval_batches=2, max_steps=3))
    (row,) = _log(tmp_path / "n", "eval.jsonl")
    assert row["samples"] == 4 and not any("penetration" in k for k in row)


def test_amp_and_channels_last_are_applied(minus_val, baseline, tmp_path, monkeypatch):
    from hodata.model import train as trainer

    built = []
    real = trainer.build_model
    monkeypatch.setattr(trainer, "build_model", lambda cfg: built.append(real(cfg)) or built[-1])
    fp32 = baseline["result"]["log"][0]["loss"]
    bf16 = _train(_cfg(minus_val, tmp_path / "b", max_steps=1, amp="bf16", channels_last=True))["log"][0]["loss"]
    assert bf16 != fp32 and bf16 == pytest.approx(fp32, rel=0.05)   # bfloat16 arithmetic: close, not equal
    conv = built[-1].enc_hand.conv1.weight
    assert conv.is_contiguous(memory_format=torch.channels_last) and not conv.is_contiguous()
    torch.manual_seed(0)
    assert real(_cfg(minus_val, tmp_path / "x")).enc_hand.conv1.weight.is_contiguous()


def test_backbone_weights_load_into_both_encoders_and_another_file_needs_allowing(minus_val, tmp_path):
    from hodata.model.resnet import ResNet18
    from hodata.model.train import ConfigError, build_model

    torch.manual_seed(5)
    other = ResNet18().state_dict()
    path = tmp_path / "resnet18-other.pth"
    torch.save(other, path)
    cfg = _cfg(minus_val, tmp_path / "w", backbone_weights=str(path))
    with pytest.raises(ConfigError, match="not the ImageNet"):
        build_model(cfg)
    with pytest.warns(UserWarning):
        net = build_model({**cfg, "allow_other_backbone_weights": True})
    for enc in (net.enc_hand, net.enc_obj):
        assert torch.equal(enc.state_dict()["layer3.1.conv2.weight"], other["layer3.1.conv2.weight"])
    with pytest.raises(ConfigError, match="ImageNet weights"):
        build_model(_cfg(minus_val, tmp_path / "w", require_backbone_weights=True))


def test_a_device_that_torch_does_not_know_is_one_line(minus_val, tmp_path):
    from hodata.model.train import ConfigError, check_config

    with pytest.raises(ConfigError, match="not a torch device"):
        check_config(_cfg(minus_val, tmp_path / "d", device="gpu0"))
    assert check_config(_cfg(minus_val, tmp_path / "d", device="cpu"))["device"] == "cpu"


def test_loader_keys_and_mixing_weights_reach_the_loader(minus_val, tmp_path):
    from hodata.model.train import build_model, make_loader

    cfg = _cfg(minus_val, tmp_path / "l", train=[str(minus_val), str(minus_val)], weights=[1, 3],
               loader={"batch_size": 3, "num_workers": 0, "crop_size": 48, "epoch_batches": 2, "scale_sigma": 0.05})
    loader = make_loader(cfg, cfg["train"], "train")
    assert (loader.cfg.weights, loader.cfg.batch_size, loader.cfg.crop_size, loader.cfg.scale_sigma) == ([1, 3], 3, 48, 0.05)
    assert next(iter(loader))["image"].shape == (3, 3, 48, 48)
    torch.manual_seed(0)
    assert build_model(cfg).cfg.image_size == 48  # the model records the crop size it was built for


def test_bn_recalibration_batches_replaces_the_running_statistics(minus_val, baseline, tmp_path):
    """0: the momentum averages of training stay; n > 0: the exact mean over n batches replaces them."""
    _train(_cfg(minus_val, tmp_path / "off", bn_recalibration_batches=0))
    off, on = _weights(tmp_path / "off"), _weights(baseline["run"])  # the baseline recalibrates over 1 batch
    k = "enc_hand.bn1.running_mean"
    torch.testing.assert_close(off["enc_hand.conv1.weight"], on["enc_hand.conv1.weight"])  # the same training
    assert not torch.allclose(off[k], on[k])
    # momentum 0.1 from 0 over 3 steps keeps at most 1 - 0.9^3 = 27 % of the batch means; the exact mean is 100 %
    assert float(off[k].abs().sum()) < 0.4 * float(on[k].abs().sum())

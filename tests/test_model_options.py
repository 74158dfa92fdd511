"""Each model option changes what it says it changes (an option silently ignored is the
commonest survivor of a mutation run). Expectations are computed independently: rotations by
OpenCV's Rodrigues, fingertips from the documented vertex ids, gradients by their presence."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from hodata.stream import LoaderConfig, make_loader, to_device  # noqa: E402
from hodata.model.config import ModelConfig  # noqa: E402
from hodata.model.losses import hand_losses, object_loss, total_loss  # noqa: E402
from hodata.model.network import CollaborativeNet  # noqa: E402

STANDARD_TIPS = (4, 8, 12, 16, 20)  # thumb, index, middle, ring, little tip in the 21-joint order


@pytest.fixture(scope="module")
def batch(minus_val):
    loader = make_loader(LoaderConfig(dirs=[minus_val], mode="eval", batch_size=4, num_workers=0, crop_size=64))
    return to_device(next(iter(loader)), "cpu")


def _net(mano, **kw):
    torch.manual_seed(0)
    return CollaborativeNet(mano, ModelConfig(object_classes=20, image_size=64, **kw))


def _grads(net, loss, params):
    params = [p for p in params if p.requires_grad]
    g = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return sum(float(x.abs().sum()) for x in g if x is not None)


@pytest.mark.parametrize("detach", [True, False])
def test_detach_meshes_decides_whether_a_branch_loss_reaches_the_other_branch(mano_right, batch, detach):
    net = _net(mano_right, detach_meshes=detach, exchange_gate_init=0.5, hand_message_gate_init=None).train()
    with torch.no_grad():  # the pose head starts at zero, where the hand does not depend on its feature yet
        net.hme.pose.weight.normal_(0.0, 1e-3)
    out = net(batch["image"])
    h = hand_losses(out["hand"], batch)
    obj_loss, hand_loss = object_loss(out["obj"], batch), h["hand_joints"] + h["hand_verts"]
    hand_side = list(net.hme.parameters()) + list(net.enc_hand.parameters())
    obj_side = list(net.ome.parameters()) + list(net.enc_obj.parameters())
    across = (_grads(net, obj_loss, hand_side), _grads(net, hand_loss, obj_side))
    own = (_grads(net, hand_loss, hand_side), _grads(net, obj_loss, obj_side))
    assert min(own) > 0
    # detached: the object loss leaves the hand estimator and encoder alone, and the reverse
    assert (max(across) == 0) if detach else (min(across) > 0), across
    # either way the message layers learn from the other branch's loss
    assert _grads(net, obj_loss, list(net.gconv_hand.parameters())) > 0


def test_message_into_encoder_adds_every_message_to_the_encoder_feature(mano_right, batch):
    """P = 1: both readings are the same pass; P = 2: they differ, and "encoder" equals a pass
    computed by hand with r_obj = r⁰_obj + γφ² (not r⁰ + γφ¹ + γφ²)."""
    outs = {}
    for into in ("current", "encoder"):
        for P in (1, 2):
            net = _net(mano_right, message_into=into, iterations=P, exchange_gate_init=0.5,
                       hand_message_gate_init=None).eval()
            with torch.no_grad():
                outs[into, P] = net(batch["image"])["obj"]["verts"]
    torch.testing.assert_close(outs["current", 1], outs["encoder", 1])
    assert float((outs["current", 2] - outs["encoder", 2]).abs().max()) > 1e-4
    net = _net(mano_right, message_into="encoder", iterations=2, exchange_gate_init=0.5,
               hand_message_gate_init=None).eval()
    with torch.no_grad():
        x = batch["image"]
        r_h0, r_o0 = net.enc_hand(x), net.enc_obj(x)
        hand = net.hme(r_h0)
        phi, hh = net.gconv_hand(hand["verts"], None)
        obj = net.ome(r_o0 + net.gate_hand * phi)
        phi_o, ho = net.gconv_obj(obj["verts"], None)
        hand = net.hme(r_h0 + net.gate_obj * phi_o)
        phi2, _ = net.gconv_hand(hand["verts"], hh)
        expected = net.ome(r_o0 + net.gate_hand * phi2)["verts"]
    torch.testing.assert_close(outs["encoder", 2], expected)


def test_global_rotation_6d_is_the_same_hand_as_that_axis_angle(mano_right, batch):
    import cv2

    rotvec = np.array([0.4, -1.1, 2.0])
    R = cv2.Rodrigues(rotvec)[0]
    aa, six = _net(mano_right, exchange="none"), _net(mano_right, exchange="none", global_rotation="6d")
    with torch.no_grad():
        aa.hme.pose.bias[:3] = torch.tensor(rotvec, dtype=torch.float32)
        six.hme.pose.bias[:6] = torch.tensor(np.concatenate([R[:, 0], R[:, 1]]), dtype=torch.float32)
        a, s = aa.eval()(batch["image"])["hand"], six.eval()(batch["image"])["hand"]
    assert six.hme.pose.out_features == aa.hme.pose.out_features + 3
    torch.testing.assert_close(s["global_rotation"][0], torch.tensor(R, dtype=torch.float32), atol=1e-6, rtol=0)
    torch.testing.assert_close(s["joints"], a["joints"], atol=2e-6, rtol=0)
    torch.testing.assert_close(s["verts"], a["verts"], atol=2e-6, rtol=0)


@pytest.mark.parametrize("tips,vertex_ids", [("manopth", (745, 317, 444, 556, 673)),
                                             ("ho3d_v2", (728, 353, 442, 576, 694))])
def test_mano_tips_picks_the_fingertip_vertices(mano_right, batch, tips, vertex_ids):
    with torch.no_grad():
        hand = _net(mano_right, exchange="none", mano_tips=tips).eval()(batch["image"])["hand"]
    torch.testing.assert_close(hand["joints"][:, list(STANDARD_TIPS)], hand["verts"][:, list(vertex_ids)])


def test_atlas_scale_scales_the_decoded_shape_about_the_translation(mano_right, batch):
    with torch.no_grad():
        a = _net(mano_right, exchange="none", atlas_scale=0.2).eval()(batch["image"])["obj"]["verts"]
        b = _net(mano_right, exchange="none", atlas_scale=0.1).eval()(batch["image"])["obj"]["verts"]
    # verts = s·(atlas_scale·shape) + t: halving atlas_scale halves the offsets from the translation
    ca = a - a.mean(1, keepdim=True)
    cb = b - b.mean(1, keepdim=True)
    torch.testing.assert_close(cb, 0.5 * ca, atol=1e-6, rtol=1e-5)


def test_sizes_follow_feature_hidden_message_width_and_spiral_length(mano_right):
    net = _net(mano_right, mano_hidden=(64, 32), message_width=4, exchange="spiral", spiral_length=5, node_features=16)
    assert [m.out_features for m in net.hme.mlp if isinstance(m, torch.nn.Linear)] == [64, 32]
    assert net.gconv_hand.head.fc.in_features == 778 * 4 and net.gconv_obj.head.fc.in_features == 642 * 4
    assert net.gconv_hand.spiral.shape == (778, 5) and net.gconv_hand.lin.in_features == 3 * 5
    full = _net(mano_right, message_width=None, node_features=16)
    assert full.gconv_hand.head.proj is None and full.gconv_hand.head.fc.in_features == 778 * 16


def test_gate_inits_start_each_branch_gate_and_a_zero_gate_passes_no_message(mano_right, batch):
    """exchange_gate_init starts the gate on the object's message (into the hand branch),
    hand_message_gate_init the one on the hand's (into the object branch), null meaning the same
    as exchange_gate_init. A gate at 0 leaves its receiving branch as it is without the message:
    the object decoded from the object encoder's feature alone."""
    shipped = _net(mano_right)
    assert (float(shipped.gate_obj), float(shipped.gate_hand)) == pytest.approx((0.1, 0.0))
    both = _net(mano_right, exchange_gate_init=0.3, hand_message_gate_init=None)
    assert (float(both.gate_obj), float(both.gate_hand)) == pytest.approx((0.3, 0.3))
    apart = _net(mano_right, exchange_gate_init=0.3, hand_message_gate_init=0.05)
    assert (float(apart.gate_obj), float(apart.gate_hand)) == pytest.approx((0.3, 0.05))
    net = shipped.eval()
    with torch.no_grad():
        out = net(batch["image"])
        alone = net.ome(net.enc_obj(batch["image"]), iteration=1)["verts"]  # P = 2: the final object is iteration 1's
    torch.testing.assert_close(out["obj"]["verts"], alone)
    assert (out["phi_hand"] - 0).abs().max() > 0  # the message is made; the gate holds it back


@pytest.mark.parametrize("bounded", [True, False])
def test_bounded_messages_normalise_the_message_and_only_that(mano_right, batch, bounded):
    net = _net(mano_right, bounded_messages=bounded, exchange_gate_init=0.25, hand_message_gate_init=None).eval()
    with torch.no_grad():
        out = net(batch["image"])
    phi = out["phi_hand"]
    unit = torch.allclose(phi.mean(1), torch.zeros(len(phi)), atol=1e-5) and torch.allclose(
        phi.var(1, unbiased=False), torch.ones(len(phi)), atol=1e-3)
    assert unit == bounded
    assert float(net.gate_hand.detach()) == 0.25  # the gate is kept either way


def test_a_step_on_the_shipped_loss_lowers_the_associative_term(mano_right, batch):
    """Over training the balanced term should fall (model/README.md), so the shipped loss must
    minimise it: the same small gradient step taken on the shipped loss (asso_share 0.5) and on
    the reconstruction alone (asso_share 0) from the same network leaves L_asso lower after the
    first — by the term's own part of the step, lr·w·‖∇L_asso‖² to first order. Both gates open,
    as above: with the hand's at 0 the first step's balanced weight is 0."""
    shipped = ModelConfig().asso_share
    assert shipped > 0
    after, lr = {}, None
    for share in (shipped, 0.0):
        net = _net(mano_right, hand_message_gate_init=None).train()
        cfg = ModelConfig(object_classes=20, asso_share=share)
        params = [p for n, p in net.named_parameters() if n.startswith(("gconv_hand.", "gconv_obj."))]
        loss, stats = total_loss(net(batch["image"]), batch, cfg)
        before = float(stats["asso"])
        grads = torch.autograd.grad(loss, params)
        if lr is None:  # one step size for both: at most 1e-4 on any weight
            lr = 1e-4 / max(float(g.abs().max()) for g in grads)
            assert float(stats["asso_weight"]) > 0
        with torch.no_grad():
            for p, g in zip(params, grads):
                p -= lr * g
            after[share] = float(total_loss(net(batch["image"]), batch, cfg)[1]["asso"])
    # (not "below where it started": at this share the reconstruction's part of the step, twice
    # the term's on the messages, can raise L_asso more, measured 1.6415 -> 1.6462 here)
    assert after[shipped] < after[0.0], (before, after)


def test_asso_balance_and_share_set_the_gradient_share(mano_right, batch):
    # both gates open: at initialisation the hand's regressors start at zero, so with the hand's
    # gate at 0 (the shipped start) the messages get no reconstruction gradient and L_asso's
    # balanced weight is 0 for that first step
    net = _net(mano_right, hand_message_gate_init=None).train()
    out = net(batch["image"])
    for share in (0.1, 0.4):
        cfg = ModelConfig(object_classes=20, asso_share=share)
        _, stats = total_loss(out, batch, cfg)
        assert float(stats["asso_grad_share"]) == pytest.approx(share, rel=1e-4)
    cfg = ModelConfig(object_classes=20, asso_balance="fixed", loss_weights={"asso": 7.0})
    total, stats = total_loss(out, batch, cfg)
    assert float(stats["asso_weight"]) == 7.0
    earlier = float(stats.get("earlier_iterations", 0.0)) * cfg.iteration_loss_weight
    assert float(total) == pytest.approx(float(stats["reconstruction"] + earlier + 7.0 * stats["asso"]), rel=1e-5)
    cfg = ModelConfig(object_classes=20, loss_weights={"asso": 0.0})  # weight 0: the term is off
    total, stats = total_loss(out, batch, cfg)
    earlier = float(stats.get("earlier_iterations", 0.0)) * cfg.iteration_loss_weight
    assert "asso" not in stats and float(total) == pytest.approx(float(stats["reconstruction"]) + earlier, rel=1e-6)


def _squared_chamfer_by_loops(a, b) -> float:
    """Mean squared nearest-neighbour distance a -> b plus b -> a, by numpy broadcasting."""
    d = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    return float(d.min(1).mean() + d.min(0).mean())


def test_iteration_loss_weight_supervises_the_estimates_before_the_final_ones(mano_right, batch):
    """P = 2: the hands before each message (two) and the object of the first iteration are
    supervised with iteration_loss_weight x the mean of their terms, computed here by numpy from
    a pass done by hand; weight 0 leaves the final estimates' terms alone."""
    net = _net(mano_right, iterations=2, exchange_gate_init=0.5, hand_message_gate_init=None).eval()
    with torch.no_grad():
        net.hme.pose.weight.normal_(0.0, 1e-2)  # hands that differ from iteration to iteration
        out = net(batch["image"])
        x = batch["image"]
        r_h, r_o = net.enc_hand(x), net.enc_obj(x)
        hands = [net.hme(r_h)]
        phi, hh = net.gconv_hand(hands[0]["verts"], None)
        r_o = r_o + net.gate_hand * phi
        obj0 = net.ome(r_o, iteration=0)
        phi_o, _ = net.gconv_obj(obj0["verts"], None)
        hands.append(net.hme(r_h + net.gate_obj * phi_o))
    mm = 1000.0
    root = batch["root3d"].numpy()
    gt_j = batch["joints3d_rel"].numpy() * mm
    gt_v = (batch["hand_verts"].numpy() - root[:, None]) * mm
    gt_o = (batch["obj_points"].numpy() - root[:, None]) * mm
    has_j = batch["has_hand3d"].numpy() > 0
    has_v = (batch["has_hand_verts"].numpy() * batch["has_root3d"].numpy()) > 0
    has_o = (batch["has_obj_points"].numpy() * batch["has_root3d"].numpy()) > 0
    assert has_j.any() and has_o.any()
    hand_terms = []
    for hand in hands:
        j = ((hand["joints"].numpy() * mm - gt_j) ** 2).sum(-1).mean(-1)
        v = ((hand["verts"].numpy() * mm - gt_v) ** 2).sum(-1).mean(-1)
        hand_terms.append(j[has_j].mean() + (v[has_v].mean() if has_v.any() else 0.0))
    chamfer = np.mean([_squared_chamfer_by_loops(obj0["verts"][i].numpy() * mm, gt_o[i])
                       for i in range(len(gt_o)) if has_o[i]])
    expected = np.mean(hand_terms) + chamfer
    base = ModelConfig(object_classes=20, loss_weights={"asso": 0.0}, iteration_loss_weight=0.0)
    total0, stats0 = total_loss(out, batch, base)
    assert "earlier_iterations" not in stats0 and float(total0) == pytest.approx(float(stats0["reconstruction"]), rel=1e-6)
    cfg = ModelConfig(object_classes=20, loss_weights={"asso": 0.0}, iteration_loss_weight=0.5)
    total, stats = total_loss(out, batch, cfg)
    assert float(stats["earlier_iterations"]) == pytest.approx(expected, rel=1e-4)
    assert float(total) == pytest.approx(float(total0) + 0.5 * expected, rel=1e-4)
    assert float(stats["reconstruction"]) == pytest.approx(float(stats0["reconstruction"]), rel=1e-6)


def test_asso_scaled_divides_raw_products_by_sqrt_d():
    from hodata.model.losses import association_matrix

    ph, po = torch.tensor([[1.0, 2.0]]).repeat(2, 1), torch.tensor([[0.5, -1.0], [2.0, 0.0]])
    phi = torch.cat([ph, po], 1)
    M = phi @ phi.T
    torch.testing.assert_close(association_matrix(ph, po, None, scaled=True), torch.softmax(M / 2.0, 1))
    torch.testing.assert_close(association_matrix(ph, po, None, scaled=False), torch.softmax(M, 1))


def test_atlas_points_picks_the_icosphere_and_feature_size_is_refused_unless_512(mano_right, batch):
    net = _net(mano_right, atlas_points=162).eval()
    with torch.no_grad():
        out = net(batch["image"])
    assert out["obj"]["verts"].shape == (4, 162, 3) and net.gconv_obj.head.fc.in_features == 162 * 8
    # an icosphere of subdivision 2: every vertex on the unit sphere, 320 faces
    assert torch.allclose(net.ome.template.norm(dim=0), torch.ones(162)) and net.ome.faces.shape == (320, 3)
    for bad in ({"atlas_points": 600}, {"feature_size": 256}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ModelConfig(**bad)


def test_object_classes_and_asso_scaled_reach_the_loss(mano_right, batch):
    from hodata.model.losses import association_matrix

    net = _net(mano_right).train()
    out = net(batch["image"])
    ph, po = out["phi_hand"].detach(), out["phi_obj"].detach()
    out = {**out, "phi_hand": ph, "phi_obj": po}
    for classes, temperature, scaled in ((3, 0.1, False), (20, 0.1, False), (20, None, True)):
        cfg = ModelConfig(object_classes=classes, asso_temperature=temperature, asso_scaled=scaled,
                          asso_balance="fixed")
        _, stats = total_loss(out, batch, cfg)
        phi = torch.cat([ph, po], 1).double()
        if temperature:
            phi = phi / phi.norm(dim=1, keepdim=True)
            M = phi @ phi.T / temperature
        else:
            M = phi @ phi.T / phi.shape[1] ** 0.5
        P = torch.softmax(M, 1)
        expected = float(((torch.eye(4, dtype=torch.float64) / classes - P @ P) ** 2).sum())
        assert float(stats["asso"]) == pytest.approx(expected, rel=1e-4), (classes, temperature, scaled)
    assert association_matrix(ph, po, None).max() > association_matrix(ph, po, None, scaled=True).max()

"""Models: SegNet split, MAIN's stages and multi-robot selection, baselines, checkpoints."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from main_env.errors import CheckpointError, ConfigError
from main_env.models.checkpoint import load_checkpoint, paths, save_checkpoint
from main_env.models.main import MAIN, MainConfig
from main_env.models.segnet import BackboneConfig, SegNet, normalize
from main_env.models.variants import VARIANTS, build_model, compute_loss

S = (32, 32)  # small images keep these tests fast; the grid is then 8x8


def images(b=2, seed=0, size=S):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, 3, *size), dtype=torch.uint8, generator=g)


def test_segnet_split_and_widths():
    lite, full = BackboneConfig("lite"), BackboneConfig("full")
    assert full.feature_channels == 128 and lite.feature_channels == 32
    assert sum(len(b) for b in full.widths) == 13
    net = SegNet(lite)
    f, skips = net.encode(normalize(images()))
    assert f.shape == (2, 32, 8, 8) and len(skips) == 2
    assert net.decode(f, skips).shape == (2, 11, 32, 32)


MAIN_FAMILY = ("main", "nosimloss", "nosmoothing", "onehot")


@pytest.mark.parametrize("name", sorted(VARIANTS) + [f"{v}/compact" for v in MAIN_FAMILY])
def test_every_variant_trains_one_step(name):
    torch.manual_seed(0)
    name, _, layout = name.partition("/")
    cfg = None
    if layout:
        cfg = dataclasses.replace(VARIANTS[name].main_config, smoother=layout)
    m = build_model(name, "lite", S, main_config=cfg)
    out = m(images(), images(seed=1))
    assert out["logits"].shape == (2, 11, 32, 32)
    label = torch.randint(1, 11, (2, 32, 32))
    corr = torch.randint(0, 65, (2, 8, 8))
    loss, parts = compute_loss(m, out, label, corr)
    loss.backward()
    assert torch.isfinite(loss)
    has_corr = name in ("main", "nosmoothing", "onehot")
    assert ("corr" in parts) == has_corr
    if name == "nosimloss":  # no correspondence loss reaches its smoothing network
        assert all(p.grad is None or not p.grad.any() for p in m.smoother.parameters())


def test_main_without_peers_equals_the_local_model():
    torch.manual_seed(0)
    m = build_model("main", "lite", S).eval()
    x = images()
    with torch.no_grad():
        local = m.decode(*m.encode(x))
        assert torch.equal(m(x)["logits"], local)
        assert torch.equal(m(x, torch.zeros(2, 0, 3, *S, dtype=torch.uint8))["logits"], local)


def test_an_identical_peer_is_aligned_onto_itself():
    torch.manual_seed(0)
    m = build_model("nosmoothing", "lite", S).eval()
    x = images()
    with torch.no_grad():
        fa, skips = m.encode(x)
        aligned, best, nomatch, _ = m.align(fa, fa.clone())
        # Every cell samples a feature equal to its own (itself or an exact duplicate).
        assert torch.allclose(aligned, fa)
        out = m(x, x)
        assert torch.allclose(out["logits"], m.decode(fa, skips), atol=1e-5)


@pytest.mark.parametrize("switches", ["peer", "reset", "own"])
def test_peer_fed_cells_do_not_unpool_with_the_degraded_images_switches(switches):
    # Two primaries that differ only in their noise, every cell fed from the same peer:
    # with peer or reset switches nothing of the primary reaches the output; with the
    # receiver's own switches (the paper's literal SegNet) it does.
    torch.manual_seed(0)
    s = (32, 32)
    g = torch.Generator().manual_seed(1)
    a1 = torch.randint(0, 256, (1, 3, *s), dtype=torch.uint8, generator=g)
    a2 = torch.randint(0, 256, (1, 3, *s), dtype=torch.uint8, generator=g)
    peer = torch.randint(0, 256, (1, 3, *s), dtype=torch.uint8, generator=g)
    identity = torch.arange(64).view(1, 1, 8, 8)
    m = build_model("main", "lite", s, main_config=MainConfig(switches=switches)).eval()
    with torch.no_grad():
        o1, o2 = (m(a, peer, forced_corr=identity)["logits"] for a in (a1, a2))
        assert torch.equal(o1, o2) == (switches != "own")
        if switches == "peer":  # the peer itself, aligned onto itself: its own output
            assert torch.allclose(m(peer, peer, forced_corr=identity)["logits"],
                                  m.decode(*m.encode(peer)), atol=1e-5)


def test_mass_selection_takes_a_peer_whose_match_mass_beats_no_match():
    torch.manual_seed(0)
    fa = torch.randn(1, 8, 8, 8)
    for rule in ("mass", "best"):
        m = build_model("nosmoothing", "lite", (32, 32), main_config=MainConfig(
            smoothing=False, selection=rule)).eval()
        with torch.no_grad():
            _, best, nomatch, logits = m.match(fa, fa.clone())
            p = logits.softmax(1)
        want = 1 - p[:, -1] if rule == "mass" else p[:, :-1].amax(1)
        assert torch.allclose(best, want, atol=1e-6) and torch.allclose(nomatch, p[:, -1])
    with pytest.raises(ConfigError, match="selection"):
        MainConfig(selection="vote")
    with pytest.raises(ConfigError, match="switches"):
        MainConfig(switches="mine")


def test_compact_raw_volume_is_the_softmax_of_negated_squared_distances():
    # NoSmoothing in the compact layout: p(j) ~ exp(-|a - b_j|^2 / T), p(no match) ~
    # exp(-|a|^2 / T) (the distance to a zero cell), computed here from scratch.
    torch.manual_seed(0)
    m = build_model("nosmoothing", "lite", (32, 32), main_config=MainConfig(
        smoothing=False, smoother="compact")).eval()
    with torch.no_grad():
        m.log_temperature.fill_(1.3)
        fa, fb = torch.randn(2, 8, 8, 8), torch.randn(2, 8, 8, 8)
        _, _, _, logits = m.match(fa, fb)
        a = fa.flatten(2).transpose(1, 2)
        bz = torch.cat([fb.flatten(2).transpose(1, 2), torch.zeros(2, 1, 8)], 1)
        want = (-torch.cdist(a, bz) ** 2 / torch.tensor(1.3).exp()).softmax(-1)
        got = logits.flatten(2).transpose(1, 2).softmax(-1)
    assert torch.allclose(got, want, atol=1e-5)


@pytest.mark.parametrize("rule", ["mass", "best"])
def test_streaming_match_equals_the_whole_volume(rule):
    # The environment's path (no logits kept, a few pairs at a time) must pick the same
    # cells with the same scores as the training path that materialises every volume,
    # also where logits are large enough that exp would overflow without a shift.
    torch.manual_seed(0)
    m = build_model("main", "lite", (64, 64), main_config=MainConfig(
        selection=rule, smoother="compact")).eval()
    with torch.no_grad():
        m.smoother.head.weight.normal_(0, 0.2)  # a smoother that does something
        for scale in (1.0, 30.0):
            fa, fb = scale * torch.randn(5, 8, 16, 16), scale * torch.randn(5, 8, 16, 16)
            i1, b1, n1, l1 = m.match(fa, fb)
            i2, b2, n2, l2 = m.match(fa, fb, with_logits=False)
            assert l2 is None and l1.shape == (5, 257, 16, 16)
            assert torch.equal(i1, i2)
            # at logits of ~1e4 (scale 30) float32's logsumexp of the whole-volume path
            # itself is good to ~1e-4
            tol = 1e-5 if scale == 1.0 else 1e-3
            assert torch.allclose(b1, b2, atol=tol) and torch.allclose(n1, n2, atol=tol)


def test_multi_robot_selection_takes_the_most_confident_peer():
    fa = torch.zeros(1, 2, 1, 3)
    peers = [torch.full((1, 2, 1, 3), 1.0), torch.full((1, 2, 1, 3), 2.0)]
    best = [torch.tensor([[[0.6, 0.2, 0.5]]]), torch.tensor([[[0.3, 0.1, 0.7]]])]
    nomatch = [torch.tensor([[[0.1, 0.7, 0.1]]]), torch.tensor([[[0.1, 0.8, 0.1]]])]
    fused, source = MAIN.select(fa, peers, best, nomatch)
    assert source.tolist() == [[[1, 0, 2]]]
    assert fused[0, 0, 0].tolist() == [1.0, 0.0, 2.0]
    # A corrupt (NaN) peer is never chosen.
    bad = [torch.full((1, 2, 1, 3), float("nan")), peers[1]]
    fused, source = MAIN.select(fa, bad, best, nomatch)
    assert source.tolist() == [[[2, 0, 2]]] and torch.isfinite(fused).all()


def test_bad_inputs_give_clear_errors():
    m = build_model("main", "lite", S)
    with pytest.raises(ValueError, match="uint8"):
        m(images().float())
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        m(images()[:, :2])
    with pytest.raises(ValueError, match="built for 32x32"):
        m(images(size=(64, 64)))
    with pytest.raises(ValueError, match="aux has batch size"):
        m(images(b=2), images(b=3))
    with pytest.raises(ConfigError, match="unknown model variant"):
        build_model("bogus")
    with pytest.raises(ConfigError, match="unknown model size"):
        build_model("main", "huge")


def test_checkpoint_round_trip_and_rejections(tmp_path):
    torch.manual_seed(0)
    m = build_model("main", "lite", S).eval()
    stem = tmp_path / "ckpt"
    save_checkpoint(stem, m, {"iteration": 7})
    loaded, meta = load_checkpoint(stem, "main", "lite")
    assert meta["iteration"] == 7 and meta["variant"] == "main"
    x = images()
    with torch.no_grad():
        assert torch.equal(loaded(x, x)["logits"], m(x, x)["logits"])
    with pytest.raises(CheckpointError, match="variant 'main', expected 'inpainting'"):
        load_checkpoint(stem, "inpainting")
    with pytest.raises(CheckpointError, match="size 'lite', expected 'full'"):
        load_checkpoint(stem, size="full")
    w, j = paths(stem)
    doc = json.loads(j.read_text())
    doc["classes"] = doc["classes"][:5]
    j.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="another class table"):
        load_checkpoint(stem)
    save_checkpoint(stem, m)
    w.write_bytes(w.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(CheckpointError, match="fails its checksum"):
        load_checkpoint(stem)
    # Half precision halves the file and still loads.
    small = tmp_path / "half"
    save_checkpoint(small, m, half=True)
    assert paths(small)[0].stat().st_size < 0.6 * w.stat().st_size
    load_checkpoint(small)


def test_checkpoints_carry_their_main_config(tmp_path):
    torch.manual_seed(0)
    m = build_model("main", "lite", S, main_config=MainConfig(selection="best",
                                                              smoother="compact")).eval()
    stem = tmp_path / "ckpt"
    save_checkpoint(stem, m)
    loaded, meta = load_checkpoint(stem)
    assert loaded.cfg == m.cfg and meta["main_config"]["selection"] == "best"
    _, j = paths(stem)
    doc = json.loads(j.read_text())
    # The stored smoother layout decides the module built; another layout is refused
    # with the layout named.
    doc["main_config"]["smoother"] = "dense"
    j.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="smoother 'dense'"):
        load_checkpoint(stem)
    # A record without the options MAIN was trained with is refused, naming them.
    dense = build_model("main", "lite", S, main_config=MainConfig(smoother="dense")).eval()
    save_checkpoint(stem, dense)
    doc = json.loads(j.read_text())
    del doc["main_config"]
    j.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="records no main_config"):
        load_checkpoint(stem)
    doc["main_config"] = {"selection": "vote"}
    j.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="bad MAIN config"):
        load_checkpoint(stem)
    doc["main_config"] = {"warp": True}
    j.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match=r"MAIN options \['warp'\]"):
        load_checkpoint(stem)
    with pytest.raises(ConfigError, match="not a MAIN variant"):
        build_model("inpainting", "lite", S, main_config=MainConfig())


def test_vgg_weights_from_a_local_file(tmp_path):
    # A torchvision-layout vgg16_bn state dict: conv/bn modules at features.{i}.
    net = SegNet(BackboneConfig("full"))
    state, i = {}, 0
    blocks = [b for b in net.enc]
    g = torch.Generator().manual_seed(0)
    for block in blocks:
        for layer in block:
            conv, bn = layer[0], layer[1]
            for name, t in conv.state_dict().items():
                state[f"features.{i}.{name}"] = torch.randn(t.shape, generator=g)
            for name, t in bn.state_dict().items():
                state[f"features.{i + 1}.{name}"] = (torch.rand(t.shape, generator=g) + 0.5
                                                     if t.is_floating_point() else t)
            i += 3
        i += 1  # the pooling layer
    path = tmp_path / "vgg16_bn.pth"
    torch.save(state, path)
    net.load_vgg16_bn(path)
    assert torch.equal(net.enc[0][0][0].weight, state["features.0.weight"])
    assert torch.equal(net.enc[4][2][1].running_var, state["features.41.running_var"])
    lite = SegNet(BackboneConfig("lite"))
    with pytest.raises(CheckpointError, match=r"features\.0\.weight: file \(64, 3, 3, 3\)"):
        lite.load_vgg16_bn(path)
    with pytest.raises(CheckpointError, match="does not exist"):
        lite.load_vgg16_bn(tmp_path / "missing.pth")

"""The shape auto-encoder (models.autoencoder) and its training (train, auto-encoder section).

Model and training tests use synthetic point clouds (spheres, boxes, cylinders); only the
``train_or_load`` / ``latent_codes`` test reads the procedural shape bank (tiny preset).
"""

import numpy as np
import pytest
import torch

from csnap_lib import train, weights
from csnap_lib.config import preset
from csnap_lib.losses import chamfer_distance
from csnap_lib.models.autoencoder import (
    PointCloudAE,
    PointNetEncoder,
    build_autoencoder,
    decode_codes,
    encode_bank,
    max_pool_linear,
)


def synthetic_clouds(n_points=512, seed=0):
    """Unit-diagonal-ish surface samples of a sphere, a box and a cylinder: (3, n_points, 3) float32."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n_points, 3))
    sphere = 0.29 * v / np.linalg.norm(v, axis=1, keepdims=True)
    face = rng.integers(0, 6, n_points)
    box = rng.uniform(-1, 1, (n_points, 3))
    box[np.arange(n_points), face % 3] = np.where(face < 3, -1.0, 1.0)
    box *= np.array([0.35, 0.2, 0.25])
    t = rng.uniform(0, 2 * np.pi, n_points)
    cyl = np.stack([0.2 * np.cos(t), rng.uniform(-0.35, 0.35, n_points), 0.2 * np.sin(t)], 1)
    return np.stack([sphere, box, cyl]).astype(np.float32)


def plate_and_rod(n_points=512, seed=0):
    """Two very different clouds (a flat square plate and a thin upright rod): (2, n_points, 3) float32."""
    rng = np.random.default_rng(seed)
    plate = np.stack([rng.uniform(-0.35, 0.35, n_points), np.zeros(n_points), rng.uniform(-0.35, 0.35, n_points)], 1)
    t = rng.uniform(0, 2 * np.pi, n_points)
    rod = np.stack([0.05 * np.cos(t), rng.uniform(-0.45, 0.45, n_points), 0.05 * np.sin(t)], 1)
    return np.stack([plate, rod]).astype(np.float32)


def _small_cfg(**ae):
    base = dict(n_in_points=128, n_out_points=128, batch_size=2, steps=6, lr=1e-3, jitter=0.0, seed=0)
    base.update(ae)
    return preset("tiny").replace(ae=base)


def test_output_shapes_and_any_input_count():
    torch.manual_seed(0)
    model = PointCloudAE(latent_dim=32, n_out_points=100).eval()
    for n_in in (1, 37, 300):
        x = torch.rand(4, n_in, 3) - 0.5
        assert model.encode(x).shape == (4, 32)
        assert model(x).shape == (4, 100, 3)


def test_encoder_is_invariant_to_point_order():
    torch.manual_seed(0)
    enc = PointNetEncoder(latent_dim=128).eval()
    x = torch.as_tensor(synthetic_clouds(256))
    perm = torch.randperm(256, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        torch.testing.assert_close(enc(x[:, perm]), enc(x), rtol=1e-5, atol=1e-6)
        # ... while the codes of different shapes differ
        z = enc(x)
    assert (z[0] - z[1]).abs().max() > 1e-3


def test_max_pool_linear_equals_plain_max_pool_values_and_gradients():
    torch.manual_seed(0)
    layer = torch.nn.Linear(16, 24)
    f = torch.randn(3, 50, 16, requires_grad=True)
    plain = torch.relu(layer(f)).max(dim=1).values  # (3, 24)
    g = torch.randn(3, 24)
    grads_plain = torch.autograd.grad((plain * g).sum(), [f, layer.weight, layer.bias])
    fast = max_pool_linear(f, layer)
    grads_fast = torch.autograd.grad((fast * g).sum(), [f, layer.weight, layer.bias])
    torch.testing.assert_close(fast, plain)
    for a, b in zip(grads_fast, grads_plain):
        torch.testing.assert_close(a, b)


def test_fast_max_pool_gives_the_same_codes_as_the_plain_layers():
    torch.manual_seed(0)
    enc = PointNetEncoder(latent_dim=32).eval()
    x = torch.as_tensor(synthetic_clouds(300))
    with torch.no_grad():
        f = enc.point_features(x)  # (3, 300, 256)
        plain = enc.fc(enc.mlp3(f).max(dim=1).values)  # what the layers compute without max_pool_linear
        torch.testing.assert_close(enc(x), plain, rtol=1e-5, atol=1e-5)


def _bn_layers(model):
    return [n for n, mod in model.named_modules() if isinstance(mod, torch.nn.BatchNorm1d)]


def test_batchnorm_layout_and_the_official_encoder_without_it():
    torch.manual_seed(0)
    bn_layers = _bn_layers
    course = PointCloudAE(latent_dim=16, n_out_points=32)  # default: BatchNorm before the widest layer
    assert bn_layers(course) and all(n.startswith(("encoder.mlp1", "encoder.mlp2")) for n in bn_layers(course))
    official = PointCloudAE(latent_dim=16, n_out_points=32, batch_norm=False)
    assert bn_layers(official) == [] and official.hparams()["batch_norm"] is False
    x = torch.rand(4, 64, 3) - 0.5
    for model in (course, official):
        chamfer_distance(model(x), x).backward()
        assert model.encoder.mlp1.net[0].weight.grad is not None


def test_small_autoencoder_overfits_two_shapes():
    points = plate_and_rod(512)
    cfg = _small_cfg(n_in_points=256, n_out_points=256, batch_size=2, steps=100, lr=1e-3)
    model, hist = train.train_autoencoder(cfg, points=points, checkpoint_every=0, progress=False)
    first, last = np.mean(hist["loss"][:3]), np.mean(hist["loss"][-10:])
    assert last < first / 10, (first, last)
    # the code is used: each reconstruction is far closer to its own shape than to the other one
    recon = torch.as_tensor(decode_codes(model, encode_bank(model, points)))
    gt = torch.as_tensor(points)
    own = chamfer_distance(recon, gt, reduction="none")
    swapped = chamfer_distance(recon, gt.flip(0), reduction="none")
    assert torch.all(own < swapped / 2), (own, swapped)


def test_training_batch_is_a_random_subset_of_the_target():
    pts = torch.as_tensor(synthetic_clouds(200))
    g = torch.Generator().manual_seed(0)
    inp, target = train.training_batch(pts, torch.tensor([2, 0]), n_in=50, jitter=0.0, generator=g)
    assert inp.shape == (2, 50, 3) and target.shape == (2, 200, 3)
    for b in range(2):
        d = torch.cdist(inp[b], target[b], compute_mode="donot_use_mm_for_euclid_dist")  # every input point is one of the target's points ...
        assert torch.all(d.min(dim=1).values < 1e-6)
        assert len(torch.unique(d.argmin(dim=1))) == 50  # ... and no point is used twice
    jit, _ = train.training_batch(pts, torch.tensor([0]), n_in=50, jitter=0.01, generator=g)
    d = torch.cdist(jit[0], pts[0], compute_mode="donot_use_mm_for_euclid_dist").min(dim=1).values
    assert 0 < float(d.max()) <= 0.02 * np.sqrt(3) + 1e-6  # jitter is clipped at 2 std per axis
    with pytest.raises(ValueError, match="n_in"):
        train.training_batch(pts, torch.tensor([0]), n_in=201, jitter=0.0, generator=g)


def test_checkpoint_round_trip(tmp_path):
    cfg = _small_cfg()
    model, hist = train.train_autoencoder(cfg, points=synthetic_clouds(256), checkpoint_every=0, progress=False)
    path = weights.save_autoencoder(tmp_path / "ae.pt", model, cfg, hist)
    loaded, hist2 = weights.load_autoencoder(path, cfg)
    x = torch.as_tensor(synthetic_clouds(256, seed=3))
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), model(x))
    assert not loaded.training
    np.testing.assert_allclose(hist2["loss"], hist["loss"], rtol=1e-6)


def test_mismatched_checkpoint_gives_a_clear_error(tmp_path):
    cfg = _small_cfg(n_out_points=128)
    model = build_autoencoder(cfg.ae)
    path = weights.save_autoencoder(tmp_path / "ae.pt", model, cfg)
    with pytest.raises(ValueError, match="n_out_points is 128 in the checkpoint but 256"):
        weights.load_autoencoder(path, _small_cfg(n_out_points=256))
    official = weights.save_autoencoder(tmp_path / "official.pt", PointCloudAE(128, 128, batch_norm=False), cfg)
    with pytest.raises(ValueError, match="batch_norm is False in the checkpoint but True"):
        weights.load_autoencoder(official, cfg)
    other = PointCloudAE(latent_dim=64, n_out_points=128)
    with pytest.raises(ValueError, match=r"shape mismatch encoder\.fc\.weight"):
        weights.load_state_checked(other, model.state_dict())
    state = model.state_dict()
    state.pop("decoder.net.0.bias")
    with pytest.raises(ValueError, match="missing from the checkpoint"):
        weights.load_state_checked(build_autoencoder(cfg.ae), state)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="could not read"):
        weights.load_autoencoder(tmp_path / "junk.pt")


def test_interrupted_training_resumes_to_the_same_weights(tmp_path):
    cfg = _small_cfg(steps=6)
    pts = synthetic_clouds(256)
    ref, ref_hist = train.train_autoencoder(cfg, points=pts, checkpoint_every=0, progress=False)

    class Interrupt(Exception):
        pass

    def stop_at_5(step, loss):
        if step == 5:
            raise Interrupt

    ck = tmp_path / "ae.partial.pt"
    with pytest.raises(Interrupt):
        train.train_autoencoder(cfg, points=pts, checkpoint_path=ck, checkpoint_every=2, progress=False,
                                callback=stop_at_5)
    assert ck.exists() and int(weights.load_checkpoint(ck)["step"]) == 4
    model, hist = train.train_autoencoder(cfg, points=pts, checkpoint_path=ck, checkpoint_every=2,
                                          progress=False)
    assert len(hist["loss"]) == 6
    np.testing.assert_allclose(hist["loss"], ref_hist["loss"], rtol=1e-6)
    for (k, a), b in zip(model.state_dict().items(), ref.state_dict().values()):
        torch.testing.assert_close(a, b, msg=k)


def test_train_or_load_caches_and_latent_codes_are_deterministic(tmp_data_root, monkeypatch):
    """Reads the shape bank (tiny preset, 2 steps of training)."""
    cfg = preset("tiny").replace(ae={"steps": 2})
    model = train.train_or_load(cfg, "ae", progress=False)
    assert weights.trained_path(cfg, "ae").exists() and not weights.checkpoint_path(cfg, "ae").exists()
    assert len(model.history["loss"]) == 2

    def no_training(*args, **kwargs):
        raise AssertionError("cached weights should have been loaded")

    monkeypatch.setattr(train.autoencoder, "train_autoencoder", no_training)
    again = train.train_or_load(cfg, "ae", progress=False)
    for a, b in zip(again.state_dict().values(), model.state_dict().values()):
        assert torch.equal(a, b)
    codes = train.latent_codes(cfg, "val", progress=False)
    assert len(codes) == 6 * cfg.shapes.n_val and train.latent_codes_path(cfg, "val").exists()
    sid = sorted(codes)[0]
    assert codes[sid].shape == (cfg.ae.latent_dim,) and codes[sid].dtype == np.float32
    from csnap_lib import shapes

    bank = shapes.shape_bank("val", cfg.shapes.n_val)
    direct = encode_bank(again, bank.points[:, : cfg.ae.n_in_points])
    np.testing.assert_allclose(np.stack([codes[int(s)] for s in bank.shape_ids]), direct, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="unknown model"):
        train.train_or_load(cfg, "nope")


@pytest.mark.parametrize("bad", [torch.zeros(2, 5), torch.zeros(2, 5, 2), torch.full((1, 4, 3), float("nan"))])
def test_bad_points_raise(bad):
    model = PointCloudAE(latent_dim=8, n_out_points=16)
    with pytest.raises(ValueError, match="points"):
        model.encode(bad)


def test_decode_checks_the_code_size():
    model = PointCloudAE(latent_dim=8, n_out_points=16)
    with pytest.raises(ValueError, match=r"\(B, 8\)"):
        model.decode(torch.zeros(2, 9))

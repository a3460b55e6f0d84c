"""PointNet object features: the encoder, the pretraining pieces and the committed features."""

import json
from dataclasses import asdict

import numpy as np
import pytest
import torch

from dqwarp.models.pointnet import (
    FEATURES_DIR,
    PointNetAutoEncoder,
    PointNetConfig,
    PointNetEncoder,
    PretrainConfig,
    augment_clouds,
    chamfer_distance,
    encode_objects,
    load_encoder,
    load_object_features,
    pretrain,
    sample_surface,
)
from dqwarp.objects import load_manifest


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def stored():
    ids, features = load_object_features()
    return ids, features, load_encoder()


def test_encoder_shape_sign_and_point_order():
    torch.manual_seed(0)
    enc = PointNetEncoder(PointNetConfig())
    clouds = 0.05 * torch.randn(3, 200, 3)
    f = enc(clouds)
    assert f.shape == (3, 1024)
    assert (f >= 0).all()
    perm = torch.randperm(200)
    torch.testing.assert_close(enc(clouds[:, perm]), f)
    # any number of points
    assert enc(clouds[:, :17]).shape == (3, 1024)
    ae = PointNetAutoEncoder(PointNetConfig(num_decoded=64))
    assert ae(clouds).shape == (3, 64, 3)


def test_chamfer_against_brute_force():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(2, 7, 3)), rng.normal(size=(2, 5, 3))
    d = ((a[:, :, None] - b[:, None]) ** 2).sum(-1)
    ref = d.min(2).mean(1) + d.min(1).mean(1)
    got = chamfer_distance(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-10)
    assert float(chamfer_distance(torch.from_numpy(a), torch.from_numpy(a)).abs().max()) < 1e-12


def test_augmentation_is_a_scaled_rigid_motion():
    cfg = PretrainConfig(scale_range=(0.8, 1.25), max_tilt_deg=30.0, max_offset_m=0.02)
    pts = torch.randn(4, 50, 3, dtype=torch.float64).float()
    out = augment_clouds(pts, cfg, torch.Generator().manual_seed(0))
    ratio = torch.cdist(out, out)[:, 0, 1:] / torch.cdist(pts, pts)[:, 0, 1:]
    scale = ratio.mean(1)
    assert ((ratio - scale[:, None]).abs() < 1e-4).all()  # one scale per cloud: rotation, not a shear
    assert ((scale > 0.8 - 1e-4) & (scale < 1.25 + 1e-4)).all()
    assert not torch.allclose(out, pts)


def test_surface_samples_lie_on_the_mesh():
    # unit square in z = 0 made of two triangles
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    p = sample_surface(v, f, 2000, np.random.default_rng(0))
    assert p.shape == (2000, 3)
    assert np.all(p[:, 2] == 0) and p[:, :2].min() >= 0 and p[:, :2].max() <= 1
    assert abs(p[:, 0].mean() - 0.5) < 0.03 and abs(p[:, 1].mean() - 0.5) < 0.03  # uniform by area
    np.testing.assert_array_equal(p, sample_surface(v, f, 2000, np.random.default_rng(0)))


def test_pretraining_reduces_the_chamfer_loss():
    net = PointNetConfig(point_dims=(32, 64), decoder_dims=(64,), num_decoded=64)
    cfg = PretrainConfig(
        steps=40,
        batch_size=4,
        num_points=64,
        pool_points=256,
        lr=3e-3,
        scale_range=(1.0, 1.0),
        max_tilt_deg=0.0,
        max_offset_m=0.0,
        log_every=10,
    )
    _, curve = pretrain(["055_baseball"], net, cfg)
    assert [s for s, _ in curve] == [10, 20, 30, 40]
    assert curve[-1][1] < 0.5 * curve[0][1]


def test_stored_features_cover_all_objects(stored):
    ids, features, _ = stored
    specs = load_manifest()
    assert ids == [s.ycb_id for s in specs]
    assert features.shape == (43, 1024) and features.dtype == np.float32
    assert np.isfinite(features).all() and (features >= 0).all()
    with np.load(FEATURES_DIR / "features.npz") as data:
        assert list(data["splits"]) == [s.split for s in specs]
    sub_ids, sub = load_object_features(["025_mug", "055_baseball"])
    np.testing.assert_array_equal(sub[0], features[ids.index("025_mug")])
    with pytest.raises(KeyError):
        load_object_features(["not_an_object"])


def test_build_record_trains_on_seen_objects_only_with_the_defaults():
    doc = json.loads((FEATURES_DIR / "build.json").read_text())
    seen = [s.ycb_id for s in load_manifest() if s.split == "seen"]
    assert doc["train_objects"] == seen and len(seen) == 30
    assert doc["pretrain"] == json.loads(json.dumps(asdict(PretrainConfig())))
    assert doc["pointnet"] == json.loads(json.dumps(asdict(PointNetConfig())))
    assert doc["command"].startswith("python tools/build_object_features.py")
    assert doc["loss_curve_m2"][-1][1] < doc["loss_curve_m2"][0][1]


def test_features_are_deterministic(stored):
    ids, features, encoder = stored
    cfg = PretrainConfig()
    again = encode_objects(encoder, ids, cfg.encode_points, cfg.seed)
    np.testing.assert_allclose(again, features, rtol=0, atol=1e-6)


def test_features_differ_between_objects(stored):
    _, features, _ = stored
    d = np.linalg.norm(features[:, None] - features[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    assert d.min() > 1e-2 * np.linalg.norm(features, axis=1).mean()


@pytest.mark.parametrize("count", [2048, 1024])
def test_features_are_stable_under_point_resampling(stored, count):
    ids, features, encoder = stored
    resampled = encode_objects(encoder, ids, count, seed=12345)
    cos = _unit(resampled) @ _unit(features).T  # (resampled i, stored j)
    own = np.diag(cos)
    others = np.where(np.eye(len(ids), dtype=bool), -np.inf, cos).max(axis=1)
    worst = [(ids[i], own[i], others[i]) for i in np.flatnonzero(own <= others)]
    assert not worst, worst
    # in distance: resampling moves a feature by well under the gap to the nearest other object (the closest pair,
    # baseball and orange, are both 7.3 cm spheres)
    gap = np.linalg.norm(features[:, None] - features[None], axis=-1) + np.diag(np.full(len(ids), np.inf))
    moved = np.linalg.norm(resampled - features, axis=1)
    assert (moved < 0.5 * gap.min(axis=1)).all(), (moved / gap.min(axis=1)).max()

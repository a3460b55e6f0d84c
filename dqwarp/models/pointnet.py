"""PointNet object features: encoder, self-supervised pretraining, and the stored per-object features.

The teacher's first input is a global point-cloud feature of the object (1024-D in the original, a max-pooled
post-ReLU PointNet code whose encoder was never published). dqwarp trains its own: a PointNet encoder (a shared
per-point MLP, ReLU after every layer, max-pooled over the points) inside an auto-encoder whose decoder regresses a
fixed number of points, trained with the symmetric Chamfer distance on clouds sampled from the surfaces of the 30
**seen** objects only, under random pose (yaw, tilt, offset) and scale augmentation. The 13 unseen objects are only
encoded. ``tools/build_object_features.py`` runs it and writes ``assets_usd/object_features/``:

* ``encoder.pt``: the encoder's ``state_dict`` and its :class:`PointNetConfig` fields;
* ``features.npz``: ``ids`` (43,), ``splits`` (43,), ``features`` (43, 1024) float32, each object's cloud in its
  resting object frame (``dqwarp.objects``: bounding-box centre, z up), ``PretrainConfig.encode_points`` points
  drawn with the seed (``PretrainConfig.seed``, CRC-32 of the id);
* ``build.json``: the command, both configs, the loss curve (every ``log_every`` steps) and the wall time.

Units: clouds are in metres; the encoder multiplies them by ``1 / PointNetConfig.input_scale_m`` first, so its
inputs are O(1) and the features keep the object's size.

Example:
    >>> from dqwarp.models.pointnet import load_object_features
    >>> ids, features = load_object_features()
    >>> features.shape
    (43, 1024)
"""

from __future__ import annotations

import json
import math
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

__all__ = [
    "FEATURES_DIR",
    "PointNetAutoEncoder",
    "PointNetConfig",
    "PointNetEncoder",
    "PretrainConfig",
    "augment_clouds",
    "chamfer_distance",
    "encode_objects",
    "load_encoder",
    "load_object_features",
    "object_cloud",
    "pretrain",
    "sample_surface",
    "save_encoder",
]

FEATURES_DIR = Path(__file__).resolve().parents[2] / "assets_usd" / "object_features"


@dataclass(frozen=True, kw_only=True)
class PointNetConfig:
    """Architecture of the PointNet auto-encoder.

    Attributes:
        point_dims: widths of the shared per-point MLP (ReLU after each); the last is the feature size.
        decoder_dims: hidden widths of the decoder MLP (ReLU after each).
        num_decoded: points the decoder outputs.
        input_scale_m: length [m] that becomes 1 at the encoder's input.
    """

    point_dims: tuple[int, ...] = (64, 128, 1024)
    decoder_dims: tuple[int, ...] = (512, 512)
    num_decoded: int = 256
    input_scale_m: float = 0.1

    @property
    def feature_dim(self) -> int:
        """Size of the global feature."""
        return self.point_dims[-1]


@dataclass(frozen=True, kw_only=True)
class PretrainConfig:
    """Settings of the self-supervised pretraining and of the stored encoding.

    Attributes:
        steps: optimiser steps.
        batch_size: clouds per step (objects drawn with replacement from the training objects).
        num_points: points per training cloud, drawn from each object's pool.
        pool_points: surface points sampled once per training object.
        lr: Adam learning rate (cosine decay to 5 % over ``steps``).
        scale_range: isotropic scale factor range of the augmentation.
        max_tilt_deg: largest tilt [deg] of the augmentation about a random horizontal axis (the yaw is uniform).
        max_offset_m: largest offset [m] per axis of the augmentation.
        encode_points: points of the cloud each object is encoded from.
        seed: seed of the weights, the pools, the batches and the encoded clouds.
        log_every: steps between two entries of the loss curve.
        threads: torch intra-op threads (0: torch's default).
    """

    steps: int = 300
    batch_size: int = 16
    num_points: int = 256
    pool_points: int = 4096
    lr: float = 1.0e-3
    scale_range: tuple[float, float] = (0.8, 1.25)
    max_tilt_deg: float = 30.0
    max_offset_m: float = 0.02
    encode_points: int = 2048
    seed: int = 0
    log_every: int = 25
    threads: int = 0


# ---------------------------------------------------------------------------------------------------------------------
# point clouds


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Points drawn uniformly (by area) on a triangle mesh.

    Args:
        vertices: mesh vertices (V, 3) [m].
        faces: triangles (F, 3), vertex indices.
        count: number of points.
        rng: random generator (the draw is a function of its state only).

    Returns:
        Points (count, 3) float32 [m].

    Raises:
        ValueError: if the mesh has no area.
    """
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    if not total > 0.0:
        raise ValueError("mesh has no area")
    face = rng.choice(len(tri), size=count, p=area / total)
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1.0
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    t = tri[face]
    points = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    return points.astype(np.float32)


def object_cloud(object_id: str, count: int, seed: int = 0) -> np.ndarray:
    """Surface points of one manifest object's render mesh, in its object frame.

    The stream is seeded by (``seed``, CRC-32 of the id), so each object's cloud is reproducible on its own.

    Args:
        object_id: YCB id of an object of ``assets_usd/objects/manifest.json``.
        count: number of points.
        seed: seed.

    Returns:
        Points (count, 3) float32 [m].
    """
    from dqwarp.objects import get_object, load_object_geometry

    geometry = load_object_geometry(get_object(object_id))
    rng = np.random.default_rng([seed, zlib.crc32(object_id.encode())])
    return sample_surface(geometry.render_vertices, geometry.render_faces, count, rng)


def augment_clouds(points: torch.Tensor, cfg: PretrainConfig, generator: torch.Generator) -> torch.Tensor:
    """Random pose and scale of each cloud: uniform yaw, a tilt about a random horizontal axis, scale, offset.

    Args:
        points: clouds (B, N, 3) [m], torch.
        cfg: ``scale_range``, ``max_tilt_deg`` and ``max_offset_m`` are used.
        generator: ``torch.Generator`` of the draw.

    Returns:
        Transformed clouds (B, N, 3) [m]: ``scale * R p + offset``, R = R_tilt R_yaw.
    """
    b = points.shape[0]

    def uniform(lo: float, hi: float, *shape: int):
        return lo + (hi - lo) * torch.rand(*shape, generator=generator)

    yaw = uniform(-math.pi, math.pi, b)
    c, s, z, o = torch.cos(yaw), torch.sin(yaw), torch.zeros(b), torch.ones(b)
    r_yaw = torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], -2)
    # tilt: Rodrigues rotation about the horizontal unit axis (cos a, sin a, 0)
    a = uniform(-math.pi, math.pi, b)
    angle = uniform(0.0, math.radians(cfg.max_tilt_deg), b)
    k = torch.stack([torch.cos(a), torch.sin(a), z], -1)
    kx = torch.zeros(b, 3, 3)
    kx[:, 0, 2], kx[:, 1, 2] = k[:, 1], -k[:, 0]
    kx[:, 2, 0], kx[:, 2, 1] = -k[:, 1], k[:, 0]
    eye = torch.eye(3).expand(b, 3, 3)
    r_tilt = eye + torch.sin(angle)[:, None, None] * kx + (1.0 - torch.cos(angle))[:, None, None] * (kx @ kx)
    scale = uniform(cfg.scale_range[0], cfg.scale_range[1], b)
    offset = uniform(-cfg.max_offset_m, cfg.max_offset_m, b, 3)
    rot = r_tilt @ r_yaw
    return scale[:, None, None] * points @ rot.transpose(1, 2) + offset[:, None, :]


def chamfer_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric Chamfer distance: mean squared distance to the nearest point, both ways, summed.

    Args:
        a: clouds (B, N, 3).
        b: clouds (B, M, 3).

    Returns:
        Distances (B,) [squared input units].
    """
    d = torch.cdist(a, b).square()  # (B, N, M)
    return d.min(dim=2).values.mean(dim=1) + d.min(dim=1).values.mean(dim=1)


# ---------------------------------------------------------------------------------------------------------------------
# networks


class PointNetEncoder(nn.Module):
    """The PointNet encoder: clouds (B, N, 3) [m] -> global features (B, ``cfg.feature_dim``), non-negative.

    A shared per-point MLP (``Linear`` + ReLU per layer of ``cfg.point_dims``) applied to ``p / input_scale_m``,
    then the maximum over the points, so the feature does not depend on the order of the points.
    """

    def __init__(self, cfg: PointNetConfig):
        super().__init__()
        layers: list[nn.Module] = []
        width = 3
        for dim in cfg.point_dims:
            layers += [nn.Linear(width, dim), nn.ReLU()]
            width = dim
        self.point_mlp = nn.Sequential(*layers)
        self.inv_scale = 1.0 / cfg.input_scale_m
        self.cfg = cfg

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """Features (..., feature_dim) of clouds (..., N, 3) [m]."""
        return self.point_mlp(points * self.inv_scale).amax(dim=-2)


class PointNetAutoEncoder(nn.Module):
    """Encoder plus decoder: clouds (B, N, 3) [m] -> reconstructed clouds (B, ``cfg.num_decoded``, 3) [m]."""

    def __init__(self, cfg: PointNetConfig):
        super().__init__()
        self.encoder = PointNetEncoder(cfg)
        layers: list[nn.Module] = []
        width = cfg.feature_dim
        for dim in cfg.decoder_dims:
            layers += [nn.Linear(width, dim), nn.ReLU()]
            width = dim
        layers.append(nn.Linear(width, 3 * cfg.num_decoded))
        self.decoder = nn.Sequential(*layers)
        self.cfg = cfg

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """Reconstruction (B, num_decoded, 3) [m] of clouds (B, N, 3) [m]."""
        out = self.decoder(self.encoder(points))
        return out.view(points.shape[0], self.cfg.num_decoded, 3) * self.cfg.input_scale_m


# ---------------------------------------------------------------------------------------------------------------------
# pretraining and encoding


def pretrain(
    object_ids: Sequence[str],
    net_cfg: PointNetConfig | None = None,
    cfg: PretrainConfig | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> tuple[PointNetAutoEncoder, list[tuple[int, float]]]:
    """Train the auto-encoder on the surfaces of ``object_ids`` (the seen objects) with the Chamfer loss.

    Args:
        object_ids: training objects.
        net_cfg: architecture; default ``PointNetConfig()``.
        cfg: settings; default ``PretrainConfig()``.
        progress: called after every step with (step, loss [m^2]).

    Returns:
        (the trained auto-encoder in eval mode, the loss curve as a list of (step, mean loss [m^2] since the last
        entry)).
    """
    net_cfg = net_cfg if net_cfg is not None else PointNetConfig()
    cfg = cfg if cfg is not None else PretrainConfig()
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    generator = torch.Generator().manual_seed(cfg.seed)
    pools = torch.from_numpy(np.stack([object_cloud(i, cfg.pool_points, cfg.seed + 1) for i in object_ids]))
    model = PointNetAutoEncoder(net_cfg)
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda s: 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * min(s, cfg.steps) / cfg.steps))
    )
    curve: list[tuple[int, float]] = []
    running, n_running = 0.0, 0
    model.train()
    for step in range(1, cfg.steps + 1):
        obj = torch.randint(len(object_ids), (cfg.batch_size,), generator=generator)
        idx = torch.randint(cfg.pool_points, (cfg.batch_size, cfg.num_points), generator=generator)
        clouds = augment_clouds(pools[obj[:, None], idx], cfg, generator)
        loss = chamfer_distance(model(clouds), clouds).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        value = float(loss.detach())
        running, n_running = running + value, n_running + 1
        if step % cfg.log_every == 0 or step == cfg.steps:
            curve.append((step, running / n_running))
            running, n_running = 0.0, 0
        if progress is not None:
            progress(step, value)
    model.eval()
    return model, curve


def encode_objects(encoder: PointNetEncoder, object_ids: Sequence[str], count: int, seed: int) -> np.ndarray:
    """Features of the objects' clouds (``object_cloud(id, count, seed)``, resting object frame).

    Args:
        encoder: a :class:`PointNetEncoder`.
        object_ids: objects.
        count: points per cloud.
        seed: seed of the clouds.

    Returns:
        Features (len(object_ids), feature_dim) float32.
    """
    clouds = torch.from_numpy(np.stack([object_cloud(i, count, seed) for i in object_ids]))
    with torch.no_grad():
        return encoder(clouds).numpy().astype(np.float32)


def load_encoder(path: str | Path | None = None) -> PointNetEncoder:
    """The stored encoder (``encoder.pt``), in eval mode.

    Raises:
        FileNotFoundError: if it is missing (build it with ``tools/build_object_features.py``).
    """
    path = Path(path) if path is not None else FEATURES_DIR / "encoder.pt"
    if not path.is_file():
        raise FileNotFoundError(f"encoder not found: {path} (build it with tools/build_object_features.py)")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    cfg = PointNetConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in blob["config"].items()})
    encoder = PointNetEncoder(cfg)
    encoder.load_state_dict(blob["state_dict"])
    return encoder.eval()


def save_encoder(encoder: PointNetEncoder, path: str | Path) -> None:
    """Write an encoder's ``state_dict`` and config (read back by :func:`load_encoder`)."""
    torch.save({"config": asdict(encoder.cfg), "state_dict": encoder.state_dict()}, Path(path))


def load_object_features(
    object_ids: Sequence[str] | None = None, path: str | Path | None = None
) -> tuple[list[str], np.ndarray]:
    """The stored per-object features (``features.npz``), for the task's ``object_feature`` group.

    Args:
        object_ids: objects to return, in this order; default all stored ones (manifest order).
        path: the npz file; default ``assets_usd/object_features/features.npz``.

    Returns:
        The ids and their features (len(ids), 1024) float32.

    Raises:
        FileNotFoundError: if the file is missing.
        KeyError: for an id without a stored feature.
    """
    path = Path(path) if path is not None else FEATURES_DIR / "features.npz"
    if not path.is_file():
        raise FileNotFoundError(f"object features not found: {path} (build them with tools/build_object_features.py)")
    with np.load(path) as data:
        ids = [str(i) for i in data["ids"]]
        features = data["features"].astype(np.float32)
    if object_ids is None:
        return ids, features
    row = {i: k for k, i in enumerate(ids)}
    missing = [i for i in object_ids if i not in row]
    if missing:
        raise KeyError(f"no stored feature for {missing} in {path}")
    return list(object_ids), features[[row[i] for i in object_ids]]


def build_record(command: str, net_cfg: PointNetConfig, cfg: PretrainConfig, curve, wall_s: float, ids) -> dict:
    """The ``build.json`` document: command, configs, loss curve, wall time, training objects."""
    return {
        "command": command,
        "pointnet": asdict(net_cfg),
        "pretrain": asdict(cfg),
        "train_objects": list(ids),
        "loss_curve_m2": [[s, round(v, 9)] for s, v in curve],
        "wall_s": round(wall_s, 1),
    }


def write_json(path: Path, doc: dict) -> None:
    """Write a JSON document with stable formatting."""
    path.write_text(json.dumps(doc, indent=1) + "\n")

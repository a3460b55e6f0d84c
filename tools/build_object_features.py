"""Pretrain the PointNet object encoder and write the 1024-D feature of every benchmark object.

The auto-encoder (``dqwarp.models.pointnet``: PointNet encoder, MLP decoder, Chamfer loss, pose and scale
augmentation) is trained on surface clouds of the **seen** objects only; then all 43 objects (seen and unseen) are
encoded in their resting object frame. Writes ``encoder.pt``, ``features.npz`` and ``build.json`` (command, settings,
loss curve, wall time) to ``--out-dir`` (default ``assets_usd/object_features/``).

Run ``python tools/build_object_features.py [--steps N] [--seed S] [--out-dir DIR]``. Prints a JSON summary and a
one-line summary. The defaults take about 4 minutes on two busy CPU cores.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dqwarp.models.pointnet import (
    FEATURES_DIR,
    PointNetConfig,
    PretrainConfig,
    build_record,
    encode_objects,
    pretrain,
    save_encoder,
    write_json,
)
from dqwarp.objects import load_manifest


def main(argv: list[str] | None = None) -> int:
    defaults = PretrainConfig()
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=defaults.steps, help="optimiser steps")
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size, help="clouds per step")
    parser.add_argument("--num-points", type=int, default=defaults.num_points, help="points per training cloud")
    parser.add_argument("--lr", type=float, default=defaults.lr, help="Adam learning rate")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed of weights, clouds and batches")
    parser.add_argument("--threads", type=int, default=defaults.threads, help="torch threads (0: default)")
    parser.add_argument("--out-dir", type=Path, default=FEATURES_DIR, help="output folder")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.batch_size < 1 or args.num_points < 1:
        parser.error("--steps, --batch-size and --num-points must be positive")
    cfg = replace(
        defaults,
        steps=args.steps,
        batch_size=args.batch_size,
        num_points=args.num_points,
        lr=args.lr,
        seed=args.seed,
        threads=args.threads,
    )
    net_cfg = PointNetConfig()
    specs = load_manifest()
    seen = [s.ycb_id for s in specs if s.split == "seen"]
    ids = [s.ycb_id for s in specs]

    start = time.perf_counter()
    with tqdm(total=cfg.steps, desc="pointnet pretrain", unit="step") as bar:

        def progress(step: int, loss: float) -> None:
            bar.update(1)
            bar.set_postfix(chamfer_m2=f"{loss:.2e}")

        model, curve = pretrain(seen, net_cfg, cfg, progress)
    features = encode_objects(model.encoder, ids, cfg.encode_points, cfg.seed)
    wall = time.perf_counter() - start

    out = args.out_dir
    out.mkdir(parents=True, exist_ok=True)
    save_encoder(model.encoder, out / "encoder.pt")
    np.savez_compressed(
        out / "features.npz",
        ids=np.array(ids),
        splits=np.array([s.split for s in specs]),
        features=features,
    )
    command = "python tools/build_object_features.py " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)
    )
    write_json(out / "build.json", build_record(command.strip(), net_cfg, cfg, curve, wall, seen))

    norms = np.linalg.norm(features, axis=1)
    unit = features / norms[:, None]
    cos = unit @ unit.T
    np.fill_diagonal(cos, -np.inf)
    summary = {
        "out_dir": str(out),
        "objects": len(ids),
        "train_objects": len(seen),
        "feature_dim": int(features.shape[1]),
        "final_chamfer_m2": curve[-1][1],
        "first_chamfer_m2": curve[0][1],
        "max_cosine_between_objects": round(float(cos.max()), 4),
        "active_dims": int((features.max(axis=0) > 0).sum()),
        "wall_s": round(wall, 1),
        "config": {f.name: getattr(cfg, f.name) for f in fields(cfg)},
    }
    print(json.dumps(summary, indent=1))
    print(
        f"object features: {len(ids)} objects x {features.shape[1]}, chamfer {curve[0][1]:.2e} -> {curve[-1][1]:.2e} "
        f"m^2 in {wall:.0f} s, written to {out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""How fast does an LLP checkpoint walk when told to? Mean forward speed per commanded speed.

``python tools/llp_speed.py [--checkpoint checkpoints/llp/model.pt] [--speeds 0.6 -0.6 0.3] [--worlds 32]
[--yaw 0] [--seconds 3] [--settle-s 1] [--terrain rough] [--seed 5] [--set key=value ...] [--zero-policy] [--json OUT]``

For each commanded forward speed (yaw rate ``--yaw`` [rad/s], default 0; never resampled, no standing commands,
no pushes) it runs the checkpoint's policy in ``--worlds`` worlds for ``--settle-s`` + ``--seconds`` and reports
the mean forward velocity of the trunk in its heading frame [m/s] and its mean yaw rate [rad/s] over the last
``--seconds``, with the worlds' spread and the falls. A direct look at what ``vx_rms_error`` summarises: a policy
that stands still scores about 0 here whatever its command. The task fields the checkpoint was trained with come
from its ``config.json`` (``dqwarp.policies.llp``). ``--zero-policy`` replaces the policy by zero actions (what the
task's gait prior alone does, with ``--set gait_prior_lift=0.2``); ``--set`` overrides task fields as in
``dqwarp.train``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _zero_policy(num_envs: int, num_actions: int):
    """Policy returning zero actions (N, A) whatever the observation."""
    import torch

    zeros = torch.zeros(num_envs, num_actions)
    return lambda obs: zeros


def measure(args: argparse.Namespace) -> dict:
    import torch

    from dqwarp.platform import quat_yaw
    from dqwarp.policies.llp import load_llp_policy, trained_task_overrides
    from dqwarp.tasks.locomotion import LocomotionConfig, LocomotionTask, make_locomotion_cfg
    from dqwarp.terrain import make_terrain_cfg
    from dqwarp.train import parse_overrides

    torch.set_num_threads(1)
    over = trained_task_overrides(args.checkpoint)
    for key in ("cmd_period_s", "vx_range", "yaw_range", "stand_prob", "push_interval_s"):
        over.pop(key, None)
    over.update(parse_overrides(args.set, LocomotionConfig))
    rows = []
    for vx in args.speeds:
        cfg = make_locomotion_cfg(
            **over,
            num_envs=args.worlds,
            seed=args.seed,
            terrain=make_terrain_cfg(mode=args.terrain),
            push_interval_s=0.0,
            terrain_curriculum=False,
            vx_range=(vx, vx),
            yaw_range=(args.yaw, args.yaw),
            stand_prob=0.0,
            cmd_period_s=1.0e6,
        )
        task = LocomotionTask(cfg)
        if args.zero_policy:
            policy = _zero_policy(task.num_envs, task.num_actions)
        else:
            policy = load_llp_policy(task, args.checkpoint)
        obs = task.get_observations()
        settle = round(args.settle_s / task.control_dt)
        steps = settle + round(args.seconds / task.control_dt)
        speeds, yaw_rates, falls = [], [], 0
        for s in range(steps):
            with torch.inference_mode():
                actions = policy(obs)
            obs, _, dones, extras = task.step(actions)
            falls += int((dones & ~extras["time_outs"].bool()).sum())
            if s >= settle:
                yaw = quat_yaw(task.world.root_pose[:, 3:7].numpy())
                v = task.world.root_vel[:, :3].numpy()
                speeds.append(np.cos(yaw) * v[:, 0] + np.sin(yaw) * v[:, 1])
                yaw_rates.append(task.world.root_vel[:, 5].numpy())
        per_world = np.mean(speeds, axis=0)
        rows.append(
            {
                "command_mps": vx,
                "yaw_command_rad_s": args.yaw,
                "mean_speed_mps": float(per_world.mean()),
                "world_std_mps": float(per_world.std()),
                "mean_yaw_rate_rad_s": float(np.mean(yaw_rates)),
                "falls": falls,
            }
        )
    return {"checkpoint": str(args.checkpoint), "config": {k: str(v) for k, v in vars(args).items()}, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, default=REPO / "checkpoints" / "llp" / "model.pt")
    ap.add_argument("--speeds", type=float, nargs="+", default=[0.6, -0.6, 0.3], help="commanded vx [m/s]")
    ap.add_argument("--yaw", type=float, default=0.0, help="commanded yaw rate [rad/s] with every speed")
    ap.add_argument("--worlds", type=int, default=32)
    ap.add_argument("--seconds", type=float, default=3.0, help="measured time [s] after the settling time")
    ap.add_argument("--settle-s", type=float, default=1.0, help="time [s] before measuring")
    ap.add_argument("--terrain", choices=("rough", "flat"), default="rough")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a task field (JSON value)")
    ap.add_argument("--zero-policy", action="store_true", help="zero actions instead of the checkpoint's policy")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.worlds < 1 or args.seconds <= 0 or args.settle_s < 0:
        raise SystemExit("--worlds must be >= 1, --seconds > 0, --settle-s >= 0")
    if not args.checkpoint.is_file():
        raise SystemExit(f"checkpoint not found: {args.checkpoint}")
    if any(not math.isfinite(v) or abs(v) > 2.0 for v in args.speeds):
        raise SystemExit("--speeds must be finite, within +-2 m/s")
    out = measure(args)
    for r in out["rows"]:
        print(
            f"command {r['command_mps']:+.2f} m/s: mean forward speed {r['mean_speed_mps']:+.3f} m/s "
            f"(worlds' std {r['world_std_mps']:.3f}), yaw command {r['yaw_command_rad_s']:+.2f} rad/s: mean yaw rate "
            f"{r['mean_yaw_rate_rad_s']:+.3f} rad/s, falls {r['falls']}"
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

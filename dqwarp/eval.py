"""``python -m dqwarp.eval``: evaluation CLIs.

``--stage llp`` evaluates the low-level policy's tracking on fixed seeds: base forward velocity and yaw rate
against their commands, the end-effector against its goal (standing and walking), falls. Writes a JSON report.
The DQ-Bench evaluation of a high-level policy (``--stage bench``) comes with the benchmark task.

Metrics (all over control steps before each world's first termination in an episode):

* ``vx_rms_error`` [m/s]: RMS of ``c_vx - v_x`` (base frame), over steps with a walking command.
* ``yaw_rate_rms_error`` [rad/s]: RMS of ``c_yaw - w_z``, over steps with a walking command.
* ``ee_pos_error_median_stand`` / ``_walk`` [m]: median distance of the EE point to its goal, standing / walking,
  after the first second of the episode.
* ``ee_orn_error_median`` [rad]: median angle between the EE (link06) orientation and the goal orientation.
* ``fall_rate``: terminated (not timed-out) episodes / episodes.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
from pathlib import Path

__all__ = ["DEFAULT_LLP_CHECKPOINT", "evaluate_llp", "main", "trained_task_overrides"]

REPO = Path(__file__).resolve().parents[1]
DEFAULT_LLP_CHECKPOINT = REPO / "checkpoints" / "llp" / "model.pt"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


_PER_EVAL_FIELDS = ("num_envs", "device", "seed", "world_offset", "terrain", "push_interval_s", "terrain_curriculum")


def trained_task_overrides(checkpoint: Path) -> dict:
    """Task fields a checkpoint was trained with (leg gains, action scale, ...), from the ``config.json`` beside it.

    Fields that belong to the evaluation (worlds, seed, terrain, pushes, curriculum) are left out; a checkpoint
    without a ``config.json`` gets the defaults.
    """
    from dqwarp.tasks.locomotion import LocomotionConfig

    path = Path(checkpoint).with_name("config.json")
    if not path.is_file():
        return {}
    task = json.loads(path.read_text()).get("task", {})
    known = {f.name for f in dataclasses.fields(LocomotionConfig)}
    out = {}
    for key, val in task.items():
        if key in known and key not in _PER_EVAL_FIELDS:
            if isinstance(val, list):
                val = tuple(tuple(v) if isinstance(v, list) else v for v in val)
            out[key] = val
    return out


def load_llp_policy(task, checkpoint: Path):
    """Inference policy (obs TensorDict -> actions) of an LLP checkpoint, built with the training config."""
    from rsl_rl.runners import OnPolicyRunner

    from dqwarp.train import llp_train_cfg

    if not checkpoint.is_file():
        raise FileNotFoundError(f"checkpoint not found: {checkpoint}")
    runner = OnPolicyRunner(task, llp_train_cfg(24, 50), log_dir=None, device="cpu")
    try:
        runner.load(str(checkpoint), map_location="cpu")
    except Exception as e:  # a corrupt or foreign file
        raise ValueError(f"cannot load LLP checkpoint {checkpoint}: {e}") from e
    return runner.get_inference_policy(device="cpu")


def evaluate_llp(
    checkpoint: Path,
    *,
    episodes: int = 256,
    num_envs: int = 64,
    seed: int = 0,
    terrain: str = "rough",
    progress: bool = True,
) -> dict:
    """Run ``episodes`` 10 s episodes and return the tracking metrics (see the module docstring)."""
    import numpy as np
    import torch
    from tqdm import tqdm

    from dqwarp.tasks.locomotion import LocomotionTask, make_locomotion_cfg
    from dqwarp.terrain import make_terrain_cfg

    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise FileNotFoundError(f"checkpoint not found: {checkpoint}")
    num_envs = min(num_envs, episodes)
    cfg = make_locomotion_cfg(
        **trained_task_overrides(checkpoint),
        num_envs=num_envs,
        seed=seed,
        terrain=make_terrain_cfg(mode=terrain),
        push_interval_s=0.0,
        terrain_curriculum=False,
    )
    task = LocomotionTask(cfg)
    policy = load_llp_policy(task, checkpoint)
    rounds = -(-episodes // num_envs)
    T = task.max_episode_length
    vx_err, yaw_err, ee_stand, ee_walk, orn = [], [], [], [], []
    falls = done_eps = 0
    bar = tqdm(total=rounds * T, desc="eval llp", unit="step", disable=not progress)
    all_mask = task._all
    for _ in range(rounds):
        task._reset(all_mask)
        task._compute_obs(all_mask)
        alive = torch.ones(num_envs, dtype=torch.bool)
        fell = torch.zeros(num_envs, dtype=torch.bool)
        obs = task.get_observations()
        for t in range(T):
            with torch.inference_mode():
                actions = policy(obs)
            cmd = task.commands_t.clone()
            goal_p = task.ee_goal_t.clone()
            goal_q = torch.from_numpy(task._ee_goal_quat.numpy())
            obs, _, dones, extras = task.step(actions)
            # metrics of the state reached by this step (before an automatic reset of finished worlds)
            m = alive & ~dones
            q = task.world.root_pose[:, 3:7]
            v = _rotate_inv(q, task.world.root_vel[:, :3])
            w = _rotate_inv(q, task.world.root_vel[:, 3:6])
            walking = (cmd[:, 0].abs() > 0.2) | (cmd[:, 1].abs() > 0.5)
            sel = m & walking
            vx_err.append((cmd[sel, 0] - v[sel, 0]).numpy())
            yaw_err.append((cmd[sel, 1] - w[sel, 2]).numpy())
            if t >= 50:
                d = (task.world.ee_pose[:, :3] - goal_p).norm(dim=1)
                ee_stand.append(d[m & ~walking].numpy())
                ee_walk.append(d[m & walking].numpy())
                dot = (task.world.ee_pose[:, 3:7] * goal_q).sum(1).abs().clamp(max=1.0)
                orn.append((2 * torch.arccos(dot))[m].numpy())
            fell |= alive & dones & ~extras["time_outs"]
            alive &= ~dones
            bar.update(1)
        falls += int(fell.sum())
        done_eps += num_envs
    bar.close()
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0)  # noqa: E731
    rms = lambda x: float(np.sqrt(np.mean(np.square(x)))) if x.size else float("nan")  # noqa: E731
    med = lambda x: float(np.median(x)) if x.size else float("nan")  # noqa: E731
    return {
        "vx_rms_error": rms(cat(vx_err)),
        "yaw_rate_rms_error": rms(cat(yaw_err)),
        "ee_pos_error_median_stand": med(cat(ee_stand)),
        "ee_pos_error_median_walk": med(cat(ee_walk)),
        "ee_orn_error_median": med(cat(orn)),
        "fall_rate": falls / max(done_eps, 1),
        "episodes": done_eps,
        "episode_s": cfg.episode_s,
        "terrain": terrain,
        "seed": seed,
        "checkpoint": str(checkpoint),
        "checkpoint_sha256": _sha256(checkpoint),
        "task": {k: v for k, v in dataclasses.asdict(cfg).items() if k != "reward_terms"},
    }


def _rotate_inv(q, v):
    """Rotate vectors v (N, 3) by the inverse of quaternions q (N, 4) = (x, y, z, w)."""
    u, w = q[:, :3], q[:, 3:4]
    return v * (2 * w * w - 1) - 2 * w * u.cross(v, dim=1) + 2 * u * (u * v).sum(1, keepdim=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m dqwarp.eval",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--stage", choices=("llp", "bench"), default="bench", help="what to evaluate")
    ap.add_argument("--checkpoint", type=Path, default=None, help=f"LLP checkpoint (default {DEFAULT_LLP_CHECKPOINT})")
    ap.add_argument("--episodes", type=int, default=256, help="episodes (10 s each)")
    ap.add_argument("--num-envs", type=int, default=64, help="parallel worlds")
    ap.add_argument("--seed", type=int, default=0, help="seed of terrain, commands and resets")
    ap.add_argument("--terrain", choices=("flat", "rough"), default="rough", help="terrain")
    ap.add_argument("--json", type=Path, default=None, help="write the report here")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.stage == "bench":
        print("[dqwarp.eval] the DQ-Bench evaluation (--stage bench) is not built yet; use --stage llp", flush=True)
        return 2
    if args.episodes < 1:
        raise SystemExit("--episodes must be >= 1")
    report = evaluate_llp(
        args.checkpoint or DEFAULT_LLP_CHECKPOINT,
        episodes=args.episodes,
        num_envs=args.num_envs,
        seed=args.seed,
        terrain=args.terrain,
        progress=not args.no_progress,
    )
    text = json.dumps(report, indent=1, default=str)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

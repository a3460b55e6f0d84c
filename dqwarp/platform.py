"""The moving platform of DQ-Bench: levels 0-4 as a reference trajectory for :class:`~dqwarp.world.World`'s PD wrench.

:class:`PlatformTrajectory` owns the per-world motion state and writes the world's ``platform_ref_pos``,
``platform_ref_vel`` and ``platform_ref_quat`` once per physics step from a substep hook; the world's PD wrench then
moves the (dynamic) platform, and the object rides on it by friction. At each reset it samples the platform's
height and motion and rewrites the world's spawn arrays, so call :meth:`PlatformTrajectory.reset` *before*
``World.reset`` with the same mask. Both methods only launch kernels (no host reads), so they may be captured.

Wiring (the world captures its step at construction, so build it uncaptured and record the step once the hook
is ready, as the tasks do)::

    traj = None
    world = World(make_world_cfg(capture=False), substep_hook=lambda s: traj is not None and traj.substep(s))
    traj = PlatformTrajectory(world, make_platform_cfg(), levels=3, seed=0)
    traj.reset(mask); world.reset(mask)

See ``docs/platform.md`` for the distributions and the differences from the original.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

from dqwarp.kernels import platform as kp

__all__ = ["PlatformConfig", "PlatformTrajectory", "make_platform_cfg", "measure_object_slide", "quat_yaw"]


@dataclass(frozen=True, kw_only=True)
class PlatformConfig:
    """Motion of the platform per DQ-Bench level. Units: m, s, rad. Heights are above z = 0 (the terrain's base)."""

    top_height_range: tuple[float, float] = (0.2, 0.7)
    """Platform top height sampled uniformly at each reset [m] (the original's U[0.2, 0.7])."""
    top_height_limits: tuple[float, float] = (0.2, 0.9)
    """Band the platform top stays in while moving (level 4) [m] (the original clamps to [0.2, 0.9])."""
    level1_speed: tuple[float, float] = (0.0, 0.15)
    """Level 1 speed range [m/s]; one speed per episode."""
    level2_speed: tuple[float, float] = (0.15, 0.30)
    """Level 2 speed range [m/s]; one speed per episode."""
    arc_probability: float = 0.5
    """Probability that a level 1-2 episode is an arc (a yaw rate ~ U[-yaw_rate_max, yaw_rate_max]) [-]."""
    yaw_rate_max: float = 0.3
    """Largest yaw rate [rad/s] (arcs at levels 1-2, modes at levels 3-4)."""
    random_speed_max: float = 0.30
    """Levels 3-4: planar speed ~ U[0, max] [m/s], direction ~ U[-pi, pi) in the platform frame."""
    vertical_speed_max: float = 4.57e-4 / 0.005
    """Level 4: vertical speed ~ U[-max, max] [m/s] (the original's 4.57e-4 m per 5 ms step)."""
    mode_interval_s: tuple[float, float] = (1.2, 1.8)
    """Levels 3-4: time between mode changes, uniform, rounded to physics steps [s]."""
    max_accel: float = 0.5
    """Bound on the reference's linear acceleration [m/s^2] (ramps at starts, mode changes and walls)."""
    max_yaw_accel: float = 1.0
    """Bound on the reference's yaw acceleration [rad/s^2]."""
    max_turn_rate: float = 4.0
    """Bound on the turn rate of a level 1-2 U-turn at a wall [rad/s] (its centripetal acceleration is also bounded
    by ``max_accel``)."""
    workspace_x: tuple[float, float] = (0.8, 3.0)
    """Range of the platform centre along x, world frame [m] (the robot starts at x = 0 facing +x; the platform
    starts at ``WorldConfig.platform_pos``, 2 m ahead)."""
    workspace_y: tuple[float, float] = (-1.0, 1.0)
    """Range of the platform centre along y, world frame [m]."""


def make_platform_cfg(**overrides) -> PlatformConfig:
    """The default platform configuration, with keyword overrides."""
    return dataclasses.replace(PlatformConfig(), **overrides)


def _mix_seed(seed: int) -> int:
    # the terrain seeds wp.rand_init(seed, world) too: salt the seed so that the two streams differ
    return (int(seed) * 1_000_003 + 0x5EED) % (2**31 - 1)


class PlatformTrajectory:
    """Reference motion of each world's platform for DQ-Bench levels 0-4.

    Attributes (Warp arrays owned here, written by kernels only; N = ``world.num_worlds``):

    * ``levels`` (N,) int32: level 0-4 of each world; a task may rewrite it, the next reset of a world samples
      that world's motion for its new level.
    * ``planar_speed`` (N,) float: planar speed of the reference [m/s] after the last physics step.
    * ``speed_target`` (N,) float: levels 1-2, the episode's speed [m/s].
    * ``vel_target`` (N,) vec3: levels 3-4, the current mode's velocity (platform-local x, y; world z) [m/s].
    * ``yaw`` / ``yaw_rate`` (N,) float: reference yaw [rad] and yaw rate [rad/s].
    * ``rng`` (N,) uint32: per-world RNG state, seeded from (seed, global world index).

    Args:
        world: A :class:`~dqwarp.world.World` built with ``with_objects=True``.
        cfg: Motion configuration.
        levels: One level for all worlds, or one per world (N,).
        seed: RNG seed; world ``w`` is seeded from (seed, ``world.cfg.world_offset + w``), so a shard of a larger
            set of worlds draws the same motions.
    """

    def __init__(self, world, cfg: PlatformConfig, levels: int | Sequence[int] | np.ndarray = 0, seed: int = 0):
        if world.platform_body < 0:
            raise ValueError("PlatformTrajectory needs a World built with with_objects=True")
        wcfg = world.cfg
        n = self.num_worlds = world.num_worlds
        lv = np.broadcast_to(np.asarray(levels, dtype=np.int32), (n,)).copy()
        if lv.min() < 0 or lv.max() > 4:
            raise ValueError(f"levels must be in 0..4, got {sorted(set(lv.tolist()))}")
        self.world = world
        self.cfg = cfg
        self.dt = float(wcfg.dt)
        self.device = dev = world.device
        half_h = 0.5 * float(wcfg.platform_size[2])
        (x0, x1), (y0, y1) = cfg.workspace_x, cfg.workspace_y
        z0, z1 = (h - half_h for h in cfg.top_height_limits)
        vmax = max(cfg.level2_speed[1], cfg.level1_speed[1], cfg.random_speed_max)
        # wall band: a level 1-2 U-turn's radius (speed / turn rate, turn rate <= a / speed) and the distance a
        # level 3-4 reference needs to reverse (v^2 / (2 a), doubled: the reversal is slower when the target also
        # changes tangentially), plus 25 % for the yaw rate that keeps turning the motion meanwhile
        margin_xy = 1.25 * max(vmax * vmax / cfg.max_accel, vmax / cfg.max_turn_rate)
        vz = cfg.vertical_speed_max
        margin_z = vz * vz / cfg.max_accel
        px, py = float(wcfg.platform_pos[0]), float(wcfg.platform_pos[1])
        h0, h1 = cfg.top_height_range
        if not (x0 + margin_xy <= px <= x1 - margin_xy and y0 + margin_xy <= py <= y1 - margin_xy):
            raise ValueError(f"platform start ({px}, {py}) must lie inside the workspace shrunk by {margin_xy:.3f} m")
        if not (cfg.top_height_limits[0] <= h0 <= h1 <= cfg.top_height_limits[1]):
            raise ValueError("top_height_range must lie inside top_height_limits")
        if z1 - z0 <= 2.0 * margin_z:
            raise ValueError("top_height_limits too narrow for vertical_speed_max / max_accel")
        steps = tuple(int(round(t / self.dt)) for t in cfg.mode_interval_s)
        if steps[0] < 1 or steps[1] < steps[0]:
            raise ValueError(f"mode_interval_s {cfg.mode_interval_s} gives no valid step range at dt {self.dt}")
        self.wall_margin = (margin_xy, margin_xy, margin_z)
        """Width of the wall bands (x, y, z) [m] in which the reference turns back."""
        self._start_xy = wp.vec2(px, py)
        self._half_h = half_h
        self._lo = wp.vec3(x0, y0, z0)
        self._hi = wp.vec3(x1, y1, z1)
        self._margin = wp.vec3(*self.wall_margin)
        self._mode_steps = wp.vec2i(*steps)

        # object origin above the platform top at rest, per world: World places spawn_object that way (host read,
        # once)
        lift = world.spawn_object.numpy()[:, 2] - world.spawn_platform.numpy()[:, 2] - half_h
        self._object_lift = wp.array(lift.astype(np.float32), dtype=float, device=dev)

        self.levels = wp.array(lv, dtype=wp.int32, device=dev)
        self.rng = wp.zeros(n, dtype=wp.uint32, device=dev)
        self.yaw = wp.zeros(n, dtype=float, device=dev)
        self.yaw_rate = wp.zeros(n, dtype=float, device=dev)
        self.yaw_rate_target = wp.zeros(n, dtype=float, device=dev)
        self.speed_target = wp.zeros(n, dtype=float, device=dev)
        self.heading = wp.zeros(n, dtype=float, device=dev)
        self.turn_left = wp.zeros(n, dtype=float, device=dev)
        self.vel_target = wp.zeros(n, dtype=wp.vec3, device=dev)
        self.mode_steps_left = wp.zeros(n, dtype=wp.int32, device=dev)
        self.planar_speed = wp.zeros(n, dtype=float, device=dev)
        wp.launch(
            kp.seed_platform_rng_kernel,
            dim=n,
            inputs=[_mix_seed(seed), int(wcfg.world_offset)],
            outputs=[self.rng],
            device=dev,
        )

    def reset(self, mask: wp.array) -> None:
        """Sample a new height and motion for the worlds in ``mask`` (N,) ``wp.bool`` and rewrite their spawn.

        Writes the world's ``spawn_platform``, ``spawn_object`` and platform reference for those worlds; call
        ``world.reset(mask)`` next so that the bodies start there. Other worlds are untouched.
        """
        c, w = self.cfg, self.world
        wp.launch(
            kp.reset_platform_kernel,
            dim=self.num_worlds,
            inputs=[
                mask,
                self.levels,
                self._start_xy,
                self._half_h,
                self._object_lift,
                wp.vec2(*c.top_height_range),
                wp.vec2(*c.level1_speed),
                wp.vec2(*c.level2_speed),
                float(c.arc_probability),
                float(c.yaw_rate_max),
                float(c.random_speed_max),
                float(c.vertical_speed_max),
                self._mode_steps,
            ],
            outputs=[
                self.rng,
                w.spawn_platform,
                w.spawn_object,
                w.platform_ref_pos,
                w.platform_ref_vel,
                w.platform_ref_quat,
                self.yaw,
                self.yaw_rate,
                self.yaw_rate_target,
                self.speed_target,
                self.heading,
                self.turn_left,
                self.vel_target,
                self.mode_steps_left,
                self.planar_speed,
            ],
            device=self.device,
        )

    def substep(self, state=None) -> None:
        """Advance every world's reference by one physics step; call it from the world's substep hook.

        Args:
            state: The hook's ``newton.State`` (unused: the reference is open loop).
        """
        c, w = self.cfg, self.world
        wp.launch(
            kp.step_platform_reference_kernel,
            dim=self.num_worlds,
            inputs=[
                self.levels,
                self.dt,
                self._lo,
                self._hi,
                self._margin,
                float(c.max_accel),
                float(c.max_yaw_accel),
                float(c.max_turn_rate),
                float(c.yaw_rate_max),
                float(c.random_speed_max),
                float(c.vertical_speed_max),
                self._mode_steps,
            ],
            outputs=[
                self.rng,
                w.platform_ref_pos,
                w.platform_ref_vel,
                w.platform_ref_quat,
                self.yaw,
                self.yaw_rate,
                self.yaw_rate_target,
                self.speed_target,
                self.heading,
                self.turn_left,
                self.vel_target,
                self.mode_steps_left,
                self.planar_speed,
            ],
            device=self.device,
        )

    def __repr__(self) -> str:
        margin = tuple(round(m, 3) for m in self.wall_margin)
        return f"PlatformTrajectory(num_worlds={self.num_worlds}, wall_margin={margin})"


def quat_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw [rad] (rotation about world z, the heading) of quaternions ``q`` (..., 4) in (x, y, z, w) order."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def measure_object_slide(
    objects: Sequence[str],
    levels: Sequence[int] = (1, 2, 3, 4),
    seconds: float = 15.0,
    seed: int = 0,
    cfg: PlatformConfig | None = None,
    settle_s: float = 0.5,
    device: str = "cpu",
    physics: str | None = None,
) -> list[dict]:
    """Ride each object on the moving platform for one episode per level and measure how it moves on it.

    One :class:`~dqwarp.world.World` holds ``len(objects) * len(levels)`` worlds (flat terrain; the robot stands
    2 m away under a stiff PD, Kp 250 / Kd 6, and does not touch the platform); the step is captured. Host reads
    every control step: a measurement tool, not a training path.

    Args:
        objects: YCB ids.
        levels: Levels to run, one episode each per object.
        seconds: Episode length [s].
        seed: Seed of the world and of the motions.
        cfg: Motion configuration (default: :func:`make_platform_cfg`).
        settle_s: Time the object gets to settle onto the platform before its slide is measured [s].
        device: Warp device.

    Returns:
        One dict per world: ``level``, ``ycb_id``, ``slide_m`` (largest planar displacement of the object in the
        platform frame from its place at ``settle_s``), ``offset_m`` (largest planar distance of the object from
        the platform centre), ``drop_m`` (largest fall of the object's height above the platform below its height
        at ``settle_s``), ``on_platform`` (offset below half the platform width and drop below 2 cm),
        ``track_m`` (largest distance of the platform from its reference) and ``max_speed_m_s`` (largest planar
        speed of the reference), ``travel_m`` (largest planar distance of the platform from its start).
    """
    from dqwarp.terrain import make_terrain_cfg
    from dqwarp.world import World, make_world_cfg

    objects, levels = tuple(objects), tuple(int(lv) for lv in levels)
    k = len(objects)
    n = k * len(levels)
    traj: PlatformTrajectory | None = None

    def hook(state) -> None:
        if traj is not None:
            traj.substep(state)

    wcfg = make_world_cfg(
        num_worlds=n,
        objects=objects,
        leg_kp=250.0,
        leg_kd=6.0,
        terrain=make_terrain_cfg(mode="flat"),
        capture=False,
        seed=seed,
        device=device,
        physics=physics,
    )
    world = World(wcfg, substep_hook=hook)
    # World assigns objects by a seeded permutation, cyclically: each block of k worlds holds every object once
    traj = PlatformTrajectory(world, cfg or make_platform_cfg(), np.repeat(levels, k), seed=seed)
    mask = wp.array(np.ones(n, dtype=bool), dtype=wp.bool, device=world.device)
    traj.reset(mask)
    world.reset(mask)
    world._simulate()  # warm-up with the hook, then record the control step (as the tasks do)
    traj.reset(mask)
    world.reset(mask)
    world.capture()

    control_dt = wcfg.dt * wcfg.substeps
    half_w = 0.5 * min(wcfg.platform_size[:2])

    def rel() -> np.ndarray:
        pp, op = world.platform_pose.numpy(), world.object_pose.numpy()
        d = op[:, :3] - pp[:, :3]
        c, s = np.cos(-quat_yaw(pp[:, 3:])), np.sin(-quat_yaw(pp[:, 3:]))
        return np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)

    settle = int(round(settle_s / control_dt))
    slide, offset, drop, track, speed, travel = (np.zeros(n) for _ in range(6))
    start = world.platform_pose.numpy()[:, :2].copy()
    r0 = None
    for i in range(int(round(seconds / control_dt))):
        world.step()
        r = rel()
        offset = np.maximum(offset, np.linalg.norm(r[:, :2], axis=1))
        track = np.maximum(
            track, np.linalg.norm(world.platform_pose.numpy()[:, :3] - world.platform_ref_pos.numpy(), axis=1)
        )
        speed = np.maximum(speed, traj.planar_speed.numpy())
        travel = np.maximum(travel, np.linalg.norm(world.platform_pose.numpy()[:, :2] - start, axis=1))
        if i + 1 == settle:
            r0 = r
        elif r0 is not None:
            slide = np.maximum(slide, np.linalg.norm(r[:, :2] - r0[:, :2], axis=1))
            drop = np.maximum(drop, r0[:, 2] - r[:, 2])
    bad = world.nonfinite.numpy()
    lv = traj.levels.numpy()
    return [
        {
            "level": int(lv[w]),
            "ycb_id": world.objects[w].ycb_id,
            "slide_m": round(float(slide[w]), 5),
            "offset_m": round(float(offset[w]), 5),
            "drop_m": round(float(drop[w]), 5),
            "on_platform": bool(offset[w] < half_w and drop[w] < 0.02 and not bad[w]),
            "track_m": round(float(track[w]), 5),
            "max_speed_m_s": round(float(speed[w]), 4),
            "travel_m": round(float(travel[w]), 4),
        }
        for w in range(n)
    ]


def main(argv: Sequence[str] | None = None) -> None:
    """CLI: ``python -m dqwarp.platform`` measures the object slide per level and prints JSON and a summary."""
    import argparse
    import json

    ap = argparse.ArgumentParser(
        prog="python -m dqwarp.platform",
        description="Ride YCB objects on the moving platform (levels 1-4) and measure how far they slide on it.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument(
        "--objects",
        default="055_baseball,009_gelatin_box,006_mustard_bottle",
        help="comma-separated YCB ids, or a split name (seen, unseen, all)",
    )
    ap.add_argument("--levels", type=int, nargs="+", default=[1, 2, 3, 4])
    ap.add_argument("--seconds", type=float, default=15.0, help="episode length [s]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--max-accel", type=float, default=PlatformConfig.max_accel, help="reference acceleration bound [m/s^2]"
    )
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default=None, help="write the JSON here too")
    args = ap.parse_args(argv)
    if args.objects in ("seen", "unseen", "all"):
        from dqwarp.objects import select_objects

        objects = tuple(o.ycb_id for o in select_objects(args.objects))
    else:
        objects = tuple(o for o in args.objects.split(",") if o)
    rows = measure_object_slide(
        objects, args.levels, args.seconds, args.seed, make_platform_cfg(max_accel=args.max_accel), device=args.device
    )
    summary = {}
    for lv in sorted({r["level"] for r in rows}):
        sel = [r for r in rows if r["level"] == lv]
        worst = max(sel, key=lambda r: r["slide_m"])
        summary[lv] = {
            "median_slide_m": float(np.median([r["slide_m"] for r in sel])),
            "max_slide_m": worst["slide_m"],
            "worst": worst["ycb_id"],
            "fell_off": [r["ycb_id"] for r in sel if not r["on_platform"]],
        }
    text = json.dumps({"args": vars(args), "summary": summary, "worlds": rows}, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    print(
        " | ".join(
            f"L{lv}: slide median {s['median_slide_m'] * 1e3:.1f} mm, max {s['max_slide_m'] * 1e3:.1f} mm "
            f"({s['worst']}), fell off {len(s['fell_off'])}"
            for lv, s in summary.items()
        )
    )


if __name__ == "__main__":
    main()

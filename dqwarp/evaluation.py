"""Evaluation library: the LLP's tracking evaluation and the DQ-Bench benchmark runs, with their statistics.

:func:`evaluate_llp` runs a low-level policy checkpoint on fixed seeds and returns its tracking metrics (base
forward velocity and yaw rate against their commands, the end-effector against its goal, standing and walking,
falls); :func:`evaluate_bench` runs the fixed DQ-Bench schedule with a high-level policy (the scripted expert or a
trained teacher) and returns one :class:`dqwarp.metrics.EpisodeRecord` per episode, which
:func:`dqwarp.metrics.summarize` turns into the benchmark's tables. ``python -m dqwarp.eval`` (:mod:`dqwarp.eval`)
is the command line over both.

LLP metrics of :func:`evaluate_llp` (all over control steps before each world's first termination in an episode):

* ``vx_rms_error`` [m/s]: RMS of ``c_vx - v_x`` (base frame), over steps with a walking command;
  ``vx_rms_error_forward`` / ``_backward`` over those with ``c_vx > 0.2`` / ``< -0.2`` (a run trained on a
  forward-only curriculum shows it there).
* ``vx_rms_error_se``, ``yaw_rate_rms_error_se`` [m/s, rad/s]: standard errors of those two RMS errors
  (:func:`rms_standard_error`, clustered by world: a world's episodes share its randomised mass, COM offset and
  friction; 256 episodes in 64 worlds of iteration 7975 give 0.0035 m/s and 0.0031 rad/s). That is the
  uncertainty of one figure against a fixed bar; two checkpoints evaluated on the same seed meet the same
  commands, terrain and randomisation, and their difference varies less (``tools/llp_compare.py``, from the
  report's ``per_episode`` sums).
* ``vx_rms_error_settled``, ``yaw_rate_rms_error_settled``: the same over the steps at least ``SETTLE_S`` after the
  world's last command change (the commands jump at once, by up to 1.6 m/s and 2 rad/s: the transients after a
  jump weigh heavily in the RMS; these are the steady-state errors).
* ``vx_rms_error_by_time``: the forward-speed error's step response, a list of ``{"from_s", "to_s", "rms",
  "steps"}``: the RMS [m/s] of ``c_vx - v_x`` over the walking steps ``from_s`` to ``to_s`` [s] after the world's
  last command change (0.1 s bins up to ``SETTLE_S``, then one bin to the episode's end, ``to_s`` ``null``), and the
  number of steps in each: where ``vx_rms_error`` comes from.
* ``yaw_rate_rms_error`` [rad/s]: RMS of ``c_yaw - w_z``, over steps with a walking command;
  ``yaw_rate_mean_error`` its mean (a turning bias shows there, e.g. a drift to one side).
* ``vy_rms`` [m/s]: RMS of the lateral velocity ``v_y`` (base frame) over steps with a walking command (the
  commands never ask for one: crabwise walking).
* ``ee_pos_error_median_stand`` / ``_walk`` [m]: median distance of the EE point to its goal, standing / walking,
  after the first second of the episode, over steps whose goal is **reachable**: between ``REACH_M`` = (0.2, 0.75) m
  from the arm's shoulder joint (the stretched Z1 reaches 0.88 m; the sampled goal sphere extends beyond it).
  ``ee_reachable_fraction`` is the share of such steps, ``ee_pos_error_median_all`` the median over all steps.
* ``ee_orn_error_median`` [rad]: median angle between the EE (link06) orientation and the goal orientation.
* ``fall_rate``: terminated (not timed-out) episodes / episodes.
* ``edge_falls``: of those, the falls of a base within ``EDGE_M`` of the terrain's edge (nothing supports a robot
  beyond it); ``edge_distance_min_m`` the smallest distance of any base from the edge [m] (``null`` without
  terrain). A terrain too small for the episodes shows here, not as a policy's falls.

Standard library only at import (the CLI imports this module before it checks its arguments).
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

from dqwarp.policies.llp import load_llp_policy, trained_task_overrides

__all__ = [
    "BENCH_POLICIES",
    "EDGE_M",
    "EVALUATOR_BENCH_FIELDS",
    "REACH_M",
    "REPORTING_SEEDS",
    "SETTLE_S",
    "evaluate_bench",
    "evaluate_llp",
    "file_sha256",
    "rms_difference_standard_error",
    "rms_standard_error",
    "source_commit",
]

REACH_M = (0.2, 0.75)
"""Distance band [m] from the Z1 shoulder joint in which an EE goal counts as reachable."""
SETTLE_S = 1.0
"""Time [s] after a command change from which the ``*_settled`` errors count a step."""
EDGE_M = 0.5
"""A fall counts as an edge fall when the base was this close [m] to the terrain's edge (about the trunk's half
length)."""
EVALUATOR_BENCH_FIELDS = (
    "num_envs",
    "seed",
    "levels",
    "objects",
    "llp_checkpoint",
    "platform_distance",
    "low",
    "harness",
    "render",
)
"""Fields of the benchmark's config that :func:`evaluate_bench` sets from its own arguments."""


def source_commit() -> str:
    """The repository's short commit, with `` (modified)`` when tracked files differ from it (the figures are then
    not the commit's), or ``"unknown"`` outside a git checkout: the provenance the reports carry. Take it before a
    run: commits and edits made during a long run are not the figures' code."""
    import subprocess

    repo = Path(__file__).resolve().parents[1]
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=repo)
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, cwd=repo
    )
    return (commit.stdout.strip() or "unknown") + (" (modified)" if dirty.stdout.strip() else "")


def file_sha256(path: Path) -> str:
    """The SHA-256 of a file's bytes, as 64 hex digits (the reports name the checkpoints they ran by it)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _cluster_totals(sq_sums, counts, clusters):
    """Per-cluster sums of ``sq_sums`` and ``counts`` (each (k,)); ``clusters`` (k,) int labels, or None: each
    entry its own cluster. Returns two float64 arrays of the clusters' totals, in label order.

    Raises:
        ValueError: If the three arrays differ in length.
    """
    import numpy as np

    s, n = np.asarray(sq_sums, dtype=np.float64).ravel(), np.asarray(counts, dtype=np.float64).ravel()
    if s.size != n.size or (clusters is not None and np.asarray(clusters).size != s.size):
        raise ValueError(f"sums, counts and clusters differ in length: {s.size}, {n.size}")
    if clusters is None:
        return s, n
    _, label = np.unique(np.asarray(clusters).ravel(), return_inverse=True)
    return np.bincount(label, weights=s), np.bincount(label, weights=n)


def _rms_influence(s, n):
    """Linearised influence of each cluster on the pooled RMS ``sqrt(sum s / sum n)`` (the delta method).

    Args:
        s: Per-cluster sums of squared errors, (k,) float64 [unit^2].
        n: Per-cluster sample counts, (k,) float64, at least one sample in all.

    Returns:
        ``(s_i - MSE n_i) / (2 RMS N)``, (k,) [unit]; zeros when every error is 0.
    """
    import numpy as np

    total = n.sum()
    mse = s.sum() / total
    if mse <= 0:
        return np.zeros_like(s)
    return (s - mse * n) / (2 * np.sqrt(mse) * total)


def rms_standard_error(sq_sums, counts, clusters=None) -> float:
    """Standard error of ``sqrt(sum(sq_sums) / sum(counts))``, the RMS over all samples of all episodes.

    The clusters (by default each episode; the evaluation passes its worlds, whose randomised mass, COM and
    friction all their episodes share) are the independent units: the ratio estimator's variance by the delta
    method, ``var(MSE) = k / (k - 1) * sum((s_c - MSE n_c)^2) / (sum n)^2`` over the k clusters' totals, then
    ``se(RMS) = se(MSE) / (2 RMS)``.

    Args:
        sq_sums: Per-episode sums of squared errors, (k,) [unit^2].
        counts: Per-episode numbers of samples, (k,) (episodes without one count as samples of nothing).
        clusters: Optional cluster label of each episode, (k,) int.

    Returns:
        The standard error [unit] (NaN with fewer than two clusters or no sample; 0 with no error).

    Raises:
        ValueError: If the arrays differ in length.
    """
    import numpy as np

    s, n = _cluster_totals(sq_sums, counts, clusters)
    if s.size < 2 or n.sum() <= 0:
        return float("nan")
    k = s.size
    return float(np.sqrt(k / (k - 1) * np.square(_rms_influence(s, n)).sum()))


def rms_difference_standard_error(a_sums, a_counts, b_sums, b_counts, clusters=None) -> float:
    """Standard error of ``RMS_a - RMS_b`` for two evaluations of the same episodes (same seed, worlds and
    episode count: the same commands, terrain and randomisation), paired cluster by cluster.

    Args:
        a_sums: Per-episode sums of squared errors of the first evaluation, (k,) [unit^2].
        a_counts: Its per-episode sample counts, (k,).
        b_sums: The same of the second evaluation, (k,), episode ``i`` the same episode as the first's ``i``.
        b_counts: Its per-episode sample counts, (k,).
        clusters: Optional cluster label of each episode (the same in both), (k,) int; by default each episode.

    Returns:
        The standard error [unit] (NaN with fewer than two clusters or no sample in one of the two).

    Raises:
        ValueError: If the two hold different numbers of episodes or an array differs in length.
    """
    import numpy as np

    if np.asarray(a_sums).size != np.asarray(b_sums).size:
        raise ValueError(
            f"paired evaluations need the same episodes: {np.asarray(a_sums).size} against {np.asarray(b_sums).size}"
        )
    sa, na = _cluster_totals(a_sums, a_counts, clusters)
    sb, nb = _cluster_totals(b_sums, b_counts, clusters)
    if sa.size < 2 or na.sum() <= 0 or nb.sum() <= 0:
        return float("nan")
    k = sa.size
    return float(np.sqrt(k / (k - 1) * np.square(_rms_influence(sa, na) - _rms_influence(sb, nb)).sum()))


def evaluate_llp(
    checkpoint: Path,
    *,
    episodes: int = 256,
    num_envs: int = 64,
    seed: int = 0,
    terrain: str = "rough",
    overrides: dict | None = None,
    physics: str | None = None,
    progress: bool = True,
) -> dict:
    """Run ``episodes`` 10 s episodes and return the tracking metrics (see the module docstring).

    Args:
        checkpoint: LLP checkpoint; the task fields of the ``config.json`` beside it apply
            (:func:`trained_task_overrides`).
        episodes: Episodes of 10 s.
        num_envs: Parallel worlds (at most ``episodes``).
        seed: Seed of terrain, commands, resets and domain randomisation.
        terrain: ``"rough"`` (0 to 0.1 m) or ``"flat"``.
        overrides: :class:`~dqwarp.tasks.locomotion.LocomotionConfig` fields set on top of the trained ones
            (a diagnostic, e.g. ``{"motor_strength": (1.3, 1.3)}``; the protocol's own fields, such as the
            command ranges, may be changed too, and the report then no longer measures the issue's protocol). The
            report lists them under ``"overrides"``.
        physics: Physics backend (:data:`dqwarp.physics.PHYSICS_BACKENDS`); ``None``: the CPU's default. The
            report names the one used under ``"physics"``.
        progress: Show a progress bar.

    Returns:
        The report: the metrics above (floats, NaN where no step counts), ``episodes``, ``episode_s`` [s],
        ``terrain``, ``seed``, ``checkpoint`` and its ``checkpoint_sha256``, ``overrides``, ``physics``,
        ``per_episode`` (per episode, round by round and world by world: the sums of squared forward-speed
        [(m/s)^2] and yaw-rate [(rad/s)^2] errors over its walking steps, their number and its world) and ``task``
        (the task's configuration).

    Raises:
        FileNotFoundError: If the checkpoint does not exist.
        ValueError: If it does not load.
    """
    import numpy as np
    import torch
    from tqdm import tqdm

    from dqwarp.kernels import locomotion as kl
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
        physics=physics,
    )
    cfg = dataclasses.replace(cfg, **(overrides or {}))
    task = LocomotionTask(cfg)
    policy = load_llp_policy(task, checkpoint)
    rounds = -(-episodes // num_envs)
    T = task.max_episode_length
    vx_err, yaw_err, ee_stand, ee_walk, ee_all, orn = [], [], [], [], [], []
    vx_err_fwd, vx_err_bwd, vy, vx_settled, yaw_settled, vx_since = [], [], [], [], [], []
    ep_sums, ep_counts = {"vx": [], "yaw": []}, []  # per-episode sums of squared errors, walking steps
    settle_steps = round(SETTLE_S / task.control_dt)
    reach_n = reach_ok = 0
    shoulder = task.world.body_index["link02"]
    falls = done_eps = edge_falls = 0
    half = task.world.terrain.half_extent_m if task.world.terrain is not None else None
    edge_min = float("inf")
    bar = tqdm(total=rounds * T, desc="eval llp", unit="step", disable=not progress)
    all_mask = task._all
    for _ in range(rounds):
        task._reset(all_mask)
        task.compute_obs(all_mask)
        alive = torch.ones(num_envs, dtype=torch.bool)
        fell = torch.zeros(num_envs, dtype=torch.bool)
        obs = task.get_observations()
        last_cmd = task.commands_t.clone()
        # control steps since each world's last command change (the reset's commands: 0 at the first step)
        since = torch.full((num_envs,), -1, dtype=torch.long)
        ep_sq = {key: torch.zeros(num_envs, dtype=torch.float64) for key in ep_sums}
        ep_n = torch.zeros(num_envs, dtype=torch.long)
        for t in range(T):
            with torch.inference_mode():
                actions = policy(obs)
            cmd = task.commands_t.clone()
            since = torch.where((cmd != last_cmd).any(1), 0, since + 1)
            last_cmd = cmd
            walking = obs["policy"][:, kl.PROPRIO_WALKING] > 0.5  # the kernels' is_walking rule of these commands
            goal_p = task.ee_goal_t.clone()
            goal_q = torch.from_numpy(task._ee_goal_quat.numpy())
            if half is not None:  # distance of each base from the terrain's edge before this step [m]
                xy = task.world.root_pose[:, :2].abs()
                edge = torch.minimum(half[0] - xy[:, 0], half[1] - xy[:, 1])
                edge_min = min(edge_min, float(edge[alive].min())) if alive.any() else edge_min
            obs, _, dones, extras = task.step(actions)
            # metrics of the state reached by this step (before an automatic reset of finished worlds)
            m = alive & ~dones
            q = task.world.root_pose[:, 3:7]
            v = _rotate_inv(q, task.world.root_vel[:, :3])
            w = _rotate_inv(q, task.world.root_vel[:, 3:6])
            sel = m & walking
            e_vx, e_yaw = cmd[:, 0] - v[:, 0], cmd[:, 1] - w[:, 2]  # tracking errors of every world (N,)
            ep_sq["vx"] += torch.where(sel, e_vx, 0.0).double().square()
            ep_sq["yaw"] += torch.where(sel, e_yaw, 0.0).double().square()
            ep_n += sel
            vx_err.append(e_vx[sel].numpy())
            vx_since.append(since[sel].numpy())
            fwd, bwd = sel & (cmd[:, 0] > 0.2), sel & (cmd[:, 0] < -0.2)
            vx_err_fwd.append(e_vx[fwd].numpy())
            vx_err_bwd.append(e_vx[bwd].numpy())
            yaw_err.append(e_yaw[sel].numpy())
            st = sel & (since >= settle_steps)
            vx_settled.append(e_vx[st].numpy())
            yaw_settled.append(e_yaw[st].numpy())
            vy.append(v[sel, 1].numpy())
            if t >= 50:
                d = (task.world.ee_pose[:, :3] - goal_p).norm(dim=1)
                reach = (goal_p - task.world.body_q[:, shoulder, :3]).norm(dim=1)
                ok = (reach >= REACH_M[0]) & (reach <= REACH_M[1])
                reach_n += int(m.sum())
                reach_ok += int((m & ok).sum())
                ee_all.append(d[m].numpy())
                ee_stand.append(d[m & ~walking & ok].numpy())
                ee_walk.append(d[m & walking & ok].numpy())
                dot = (task.world.ee_pose[:, 3:7] * goal_q).sum(1).abs().clamp(max=1.0)
                orn.append((2 * torch.arccos(dot))[m].numpy())
            fell_now = alive & dones & ~extras["time_outs"]
            if half is not None:
                edge_falls += int((fell_now & (edge < EDGE_M)).sum())
            fell |= fell_now
            alive &= ~dones
            bar.update(1)
        for key, sums in ep_sums.items():
            sums.append(ep_sq[key].numpy())
        ep_counts.append(ep_n.numpy())
        falls += int(fell.sum())
        done_eps += num_envs
    bar.close()
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0)  # noqa: E731
    rms = lambda x: float(np.sqrt(np.mean(np.square(x)))) if x.size else float("nan")  # noqa: E731
    yaw_all = cat(yaw_err)
    # step-response bins on whole control steps: 0.1 s each up to SETTLE_S, then the rest
    per_bin, n_bins = round(0.1 / task.control_dt), round(SETTLE_S / 0.1)
    bin_of, vx_all = np.minimum(cat(vx_since) // per_bin, n_bins), cat(vx_err)
    by_time = []
    for k in range(n_bins + 1):
        m = bin_of == k
        hi = round(0.1 * (k + 1), 1) if k < n_bins else None
        by_time.append({"from_s": round(0.1 * k, 1), "to_s": hi, "rms": rms(vx_all[m]), "steps": int(m.sum())})
    med = lambda x: float(np.median(x)) if x.size else float("nan")  # noqa: E731
    # a world keeps its randomised mass, COM offset and friction over the rounds: its episodes are one cluster
    world_of = np.arange(done_eps) % num_envs
    se = {key: rms_standard_error(cat(sums), cat(ep_counts), world_of) for key, sums in ep_sums.items()}
    return {
        "vx_rms_error": rms(cat(vx_err)),
        "vx_rms_error_se": se["vx"],
        "vx_rms_error_forward": rms(cat(vx_err_fwd)),
        "vx_rms_error_backward": rms(cat(vx_err_bwd)),
        "vx_rms_error_settled": rms(cat(vx_settled)),
        "vx_rms_error_by_time": by_time,
        "yaw_rate_rms_error": rms(yaw_all),
        "yaw_rate_rms_error_se": se["yaw"],
        "yaw_rate_rms_error_settled": rms(cat(yaw_settled)),
        "yaw_rate_mean_error": float(np.mean(yaw_all)) if yaw_all.size else float("nan"),
        "vy_rms": rms(cat(vy)),
        "ee_pos_error_median_stand": med(cat(ee_stand)),
        "ee_pos_error_median_walk": med(cat(ee_walk)),
        "ee_orn_error_median": med(cat(orn)),
        "ee_pos_error_median_all": med(cat(ee_all)),
        "ee_reachable_fraction": reach_ok / max(reach_n, 1),
        "fall_rate": falls / max(done_eps, 1),
        "edge_falls": edge_falls,
        "edge_distance_min_m": edge_min if half is not None else None,
        "episodes": done_eps,
        "episode_s": cfg.episode_s,
        "terrain": terrain,
        "seed": seed,
        "checkpoint": str(checkpoint),
        "checkpoint_sha256": file_sha256(checkpoint),
        "overrides": dict(overrides or {}),
        "physics": task.world.physics_backend,
        # per episode (round by round, world by world): sums of squared errors over its walking steps, their
        # number and the episode's world, for paired comparisons of two checkpoints (tools/llp_compare.py)
        "per_episode": {
            "vx_sq_sum": cat(ep_sums["vx"]).tolist(),
            "yaw_rate_sq_sum": cat(ep_sums["yaw"]).tolist(),
            "walking_steps": cat(ep_counts).tolist(),
            "world": world_of.tolist(),
        },
        "task": {k: v for k, v in dataclasses.asdict(cfg).items() if k != "reward_terms"},
    }


BENCH_POLICIES = ("scripted", "teacher", "student")
"""High-level policies :func:`evaluate_bench` runs (``--policy``)."""
REPORTING_SEEDS = (100,)
"""Default seeds of benchmark tables (``--seeds``): 100 and up are reporting seeds, which no setting of the task or
the expert was ever tuned on (tuning uses seeds 0-99; docs/dqbench.md, "Tuning and reporting seeds")."""


def evaluate_bench(
    policy: str,
    *,
    levels: tuple[int, ...] = (1, 2, 3, 4),
    objects: str = "seen",
    episodes_per_object: int = 1,
    seeds: tuple[int, ...] = REPORTING_SEEDS,
    num_envs: int = 32,
    llp_checkpoint: Path | None = None,
    platform_distance: float = 2.0,
    terrain: str = "rough",
    harness: bool = False,
    low_overrides: dict | None = None,
    expert_overrides: dict | None = None,
    bench_overrides: dict | None = None,
    physics: str | None = None,
    policy_checkpoint: Path | None = None,
    progress: bool = True,
):
    """Run the fixed DQ-Bench schedule and return its records (:class:`dqwarp.metrics.EpisodeRecord`).

    For every seed and split the schedule (:func:`dqwarp.schedule.make_schedule`) holds every (level, object) pair
    of the split ``episodes_per_object`` times, each from its own key-drawn initial state; the episodes are dealt
    to tasks of ``num_envs`` worlds, one object per world (:func:`dqwarp.schedule.plan_rounds`), and every one is
    run to its end and recorded, in schedule order. The records do not depend on ``num_envs`` beyond what the
    physics and the batched policies make of the world count (tests/test_bench_schedule.py).

    Args:
        policy: ``"scripted"`` (the privileged expert), ``"teacher"`` (a trained teacher's mean action,
            :class:`dqwarp.policies.teacher.TeacherPolicy`, from ``policy_checkpoint``) or ``"student"`` (a distilled
            vision student, :class:`dqwarp.policies.student.StudentPolicy`; the cameras are rendered).
        levels: Platform levels (0-4).
        objects: ``"seen"``, ``"unseen"`` or ``"all"`` (both splits, evaluated separately), or a tuple of YCB ids
            of one split.
        episodes_per_object: Episodes per (level, object) pair, per split and seed.
        seeds: Seeds; metrics are averaged over them. Tables use reporting seeds (>= 100, :data:`REPORTING_SEEDS`).
        num_envs: Parallel worlds per task.
        platform_distance: Platform start ahead of the robot [m] (the benchmark's 2 m; a closer start isolates
            grasping from walking, a diagnostic, not the benchmark).
        terrain: ``"rough"`` (the benchmark's, 0-0.1 m) or ``"flat"`` (diagnostic).
        harness: Hold the trunk with a PD wrench (:attr:`dqwarp.tasks.dqbench.BenchConfig.harness`; diagnostic).
        low_overrides: Fields of the benchmark's low-level task configuration
            (:attr:`dqwarp.tasks.dqbench.BenchConfig.low`, a :class:`~dqwarp.tasks.locomotion.LocomotionConfig`)
            to change: friction, contact model (diagnostic).
        expert_overrides: Fields of :class:`dqwarp.policies.scripted.ExpertConfig` to change (diagnostic).
        bench_overrides: Fields of :class:`dqwarp.tasks.dqbench.BenchConfig` to change (the gripper's opening, the
            success thresholds; not those set by the arguments above: :data:`EVALUATOR_BENCH_FIELDS`).
        physics: Physics backend of the task (:data:`dqwarp.physics.PHYSICS_BACKENDS`); ``None``: the CPU's
            default.
        policy_checkpoint: The teacher's or student's checkpoint.
        progress: Show a progress bar.

    Returns:
        A list of :class:`dqwarp.metrics.EpisodeRecord`, one per scheduled episode: seed by seed, split by split,
        in schedule order.

    Raises:
        SystemExit: With a one-line message (the CLI's refusal), on an unknown policy, a teacher without a
            checkpoint, counts below 1, a platform closer than 0.5 m, ``bench_overrides`` of the evaluator's own
            fields or objects of two splits.
        RuntimeError: If a scheduled episode was not run.
    """
    import torch
    from tqdm import tqdm

    from dqwarp.metrics import EpisodeRecord
    from dqwarp.objects import get_object, select_objects
    from dqwarp.policies.scripted import ScriptedExpert, expert_config_for
    from dqwarp.policies.student import StudentPolicy
    from dqwarp.policies.teacher import TeacherPolicy, action_task_fields
    from dqwarp.schedule import make_schedule, objects_config_for, plan_rounds
    from dqwarp.tasks.dqbench import EPISODE_FIELDS, BenchConfig, BenchTask, make_bench_cfg
    from dqwarp.terrain import make_terrain_cfg

    if policy not in BENCH_POLICIES:
        raise SystemExit(f"--policy {policy!r}: expected one of {list(BENCH_POLICIES)}")
    if policy in ("teacher", "student") and policy_checkpoint is None:
        raise SystemExit(f"--policy {policy} needs --checkpoint PATH (a model_<it>.pt of a {policy} run)")
    if episodes_per_object < 1 or num_envs < 1:
        raise SystemExit("--episodes-per-object and --num-envs must be >= 1")
    if platform_distance < 0.5:
        raise SystemExit(f"--platform-distance must be >= 0.5 m (the robot's half length), got {platform_distance}")
    clash = sorted(set(bench_overrides or {}) & set(EVALUATOR_BENCH_FIELDS))
    if clash:
        raise SystemExit(f"--task {clash}: set by the evaluator's own options")
    if policy in ("teacher", "student"):  # the action space it was trained in, unless overridden
        bench_overrides = {**action_task_fields(policy_checkpoint, policy), **(bench_overrides or {})}
    low = dataclasses.replace(
        BenchConfig().low, terrain=make_terrain_cfg(mode=terrain), physics=physics, **(low_overrides or {})
    )
    if isinstance(objects, str):
        splits = {
            sp: [o.ycb_id for o in select_objects(sp)]
            for sp in (("seen", "unseen") if objects == "all" else (objects,))
        }
    else:
        split_of = {o: get_object(o).split for o in objects}
        if len(set(split_of.values())) != 1:
            raise SystemExit(f"objects {tuple(objects)} mix splits; pass the ids of one split")
        splits = {next(iter(split_of.values())): list(objects)}
    col = {name: i for i, name in enumerate(EPISODE_FIELDS)}
    teacher = None
    records = []
    total = len(seeds) * sum(len(ids) for ids in splits.values()) * len(levels) * episodes_per_object
    bar = tqdm(total=total, desc="dq-bench", unit="ep", disable=not progress)
    for seed in seeds:
        for split, ids in splits.items():
            schedule = make_schedule(
                seed=seed, split=split, levels=tuple(levels), objects=ids, episodes_per_object=episodes_per_object
            )
            done_rec: dict[int, EpisodeRecord] = {}
            for queues in plan_rounds(schedule, num_envs):
                cfg = make_bench_cfg(
                    num_envs=num_envs,
                    seed=seed,
                    levels=tuple(levels),
                    objects=objects_config_for(queues.objects, seed),
                    llp_checkpoint=str(llp_checkpoint) if llp_checkpoint else None,
                    platform_distance=platform_distance,
                    low=low,
                    harness=harness,
                    render=policy == "student",  # the student sees the rendered cameras
                    **(bench_overrides or {}),
                )
                task = BenchTask(cfg, schedule=queues)
                obs = task.get_observations()
                if policy == "scripted":
                    expert_cfg = expert_config_for(cfg, **(expert_overrides or {}))
                    expert = ScriptedExpert(task.num_envs, task.num_grasps, expert_cfg)
                elif teacher is None:  # one model for every round: it does not depend on the worlds
                    load = TeacherPolicy if policy == "teacher" else StudentPolicy
                    expert = teacher = load(policy_checkpoint, obs)
                else:  # a new round's worlds start their episodes: a recurrent student forgets the last round's
                    expert.reset(torch.ones(task.num_envs, dtype=torch.bool))
                left = int(queues.lengths.sum())
                while left > 0:
                    with torch.inference_mode():
                        actions = expert(obs)
                    obs, _, dones, _ = task.step(actions)
                    expert.reset(dones)
                    for i in torch.nonzero(dones).flatten().tolist():
                        slot = int(task.last_episode_slot[i])
                        if slot < 0:  # a world waiting for its next episode, or idle
                            continue
                        j = queues.episodes[i][slot]
                        e = schedule[j]
                        r = task.last_episode[i].tolist()
                        done_rec[j] = EpisodeRecord(
                            level=e.level,
                            split=split,
                            object_id=e.object_id,
                            category=get_object(e.object_id).category,
                            seed=seed,
                            world=i,
                            episode_index=e.episode_index,
                            **{name: _typed(name, r[col[name]]) for name in EPISODE_FIELDS},
                        )
                        left -= 1
                        bar.update(1)
                del task
            if len(done_rec) != len(schedule):
                raise RuntimeError(f"{len(schedule) - len(done_rec)} scheduled episodes were not run")
            records += [done_rec[j] for j in range(len(schedule))]
    bar.close()
    return records


def _typed(name: str, value: int):
    """A :data:`~dqwarp.tasks.dqbench.EPISODE_FIELDS` column as the record's type (flags bool, counts int)."""
    from dqwarp.tasks.dqbench import EPISODE_COUNTS

    return int(value) if name in EPISODE_COUNTS else bool(value)


def _rotate_inv(q, v):
    """Rotate vectors v (N, 3) by the inverse of quaternions q (N, 4) = (x, y, z, w)."""
    u, w = q[:, :3], q[:, 3:4]
    return v * (2 * w * w - 1) - 2 * w * u.cross(v, dim=1) + 2 * u * (u * v).sum(1, keepdim=True)



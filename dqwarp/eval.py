"""``python -m dqwarp.eval``: evaluation CLIs.

``--stage bench`` (default) runs DQ-Bench episodes of a high-level policy (``--policy scripted``, or ``--policy
teacher --checkpoint PATH``) at the given levels, splits and seeds and writes ``results.json``, ``results.md``,
``results.csv`` and plots (``dqwarp.metrics``). ``--stage llp`` evaluates the low-level policy's tracking on fixed
seeds: base forward velocity and yaw rate against their commands, the end-effector against its goal (standing and
walking), falls. Writes a JSON report. ``--set KEY=VALUE`` evaluates under changed task fields (a diagnostic,
e.g. the domain randomisation fixed; the report lists them under ``"overrides"``).

Metrics (all over control steps before each world's first termination in an episode):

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
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
from pathlib import Path

from dqwarp.cli import (
    ArgumentParser,
    UsageError,
    at_least,
    checked_physics,
    checkpoint_file,
    cli_main,
    empty_folder,
    json_file,
    object_ids,
)
from dqwarp.physics import add_physics_argument

__all__ = [
    "BENCH_LLP_CHECKPOINT",
    "BENCH_POLICIES",
    "DEFAULT_LLP_CHECKPOINT",
    "REPORTING_SEEDS",
    "evaluate_bench",
    "evaluate_llp",
    "main",
    "rms_difference_standard_error",
    "rms_standard_error",
    "trained_task_overrides",
]

REPO = Path(__file__).resolve().parents[1]
REACH_M = (0.2, 0.75)
"""Distance band [m] from the Z1 shoulder joint in which an EE goal counts as reachable."""
SETTLE_S = 1.0
"""Time [s] after a command change from which the ``*_settled`` errors count a step."""
EDGE_M = 0.5
"""A fall counts as an edge fall when the base was this close [m] to the terrain's edge (about the trunk's half
length)."""
DEFAULT_LLP_CHECKPOINT = REPO / "checkpoints" / "llp" / "model.pt"
"""The default low-level policy (``--stage llp``): the best evaluated checkpoint (checkpoints/llp/REPORT.md)."""
BENCH_LLP_CHECKPOINT = REPO / "checkpoints" / "llp" / "bench" / "model.pt"
"""The low-level policy the benchmark runs on by default (``--stage bench``, :class:`~dqwarp.tasks.dqbench.BenchTask`):
pinned, so that a retrained LLP does not change the benchmark's figures; the scripted expert's settings were chosen
and its table measured on it (iteration 6925 of run v25, sha256 7647e393...; docs/dqbench.md). ``--checkpoint``
runs the benchmark on another."""
EVALUATOR_BENCH_FIELDS = (
    "num_envs",
    "seed",
    "levels",
    "objects",
    "llp_checkpoint",
    "platform_distance",
    "low",
    "harness",
)
"""Fields of the benchmark's config that :func:`evaluate_bench` sets from its own arguments."""


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


_PER_EVAL_FIELDS = (
    "num_envs",
    "device",
    "physics",
    "physics_threads",
    "seed",
    "world_offset",
    "terrain",
    "push_interval_s",
    "terrain_curriculum",
    "vx_range",
    "yaw_range",
    "stand_prob",
)
"""Task fields set by the evaluation protocol, not taken from the checkpoint's training config (a run trained on a
command curriculum, e.g. forward speeds only, is still evaluated over the issue's full command ranges)."""


def trained_task_overrides(checkpoint: Path) -> dict:
    """Task fields a checkpoint was trained with (leg gains, action scale, ...), from the ``config.json`` beside it.

    Fields that belong to the evaluation (:data:`_PER_EVAL_FIELDS`: worlds, seed, terrain, pushes, curriculum,
    command ranges) are left out; a checkpoint without a ``config.json`` gets the defaults.
    """
    from dqwarp.train import saved_task_fields

    return saved_task_fields(Path(checkpoint).with_name("config.json"), exclude=_PER_EVAL_FIELDS)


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
        "checkpoint_sha256": _sha256(checkpoint),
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


BENCH_POLICIES = ("scripted", "teacher")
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
        policy: ``"scripted"`` (the privileged expert) or ``"teacher"`` (a trained teacher's mean action,
            :class:`dqwarp.policies.teacher.TeacherPolicy`, from ``policy_checkpoint``).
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
        policy_checkpoint: The teacher's checkpoint (``policy="teacher"``).
        progress: Show a progress bar.
    """
    import torch
    from tqdm import tqdm

    from dqwarp.metrics import EpisodeRecord
    from dqwarp.objects import get_object, select_objects
    from dqwarp.policies.scripted import ExpertConfig, ScriptedExpert
    from dqwarp.policies.teacher import TeacherPolicy
    from dqwarp.schedule import make_schedule, objects_config_for, plan_rounds
    from dqwarp.tasks.dqbench import EPISODE_FIELDS, BenchConfig, BenchTask, make_bench_cfg
    from dqwarp.terrain import make_terrain_cfg

    if policy not in BENCH_POLICIES:
        raise SystemExit(f"--policy {policy!r}: expected one of {list(BENCH_POLICIES)}")
    if policy == "teacher" and policy_checkpoint is None:
        raise SystemExit("--policy teacher needs --checkpoint PATH (a model_<it>.pt of a teacher run)")
    if episodes_per_object < 1 or num_envs < 1:
        raise SystemExit("--episodes-per-object and --num-envs must be >= 1")
    if platform_distance < 0.5:
        raise SystemExit(f"--platform-distance must be >= 0.5 m (the robot's half length), got {platform_distance}")
    clash = sorted(set(bench_overrides or {}) & set(EVALUATOR_BENCH_FIELDS))
    if clash:
        raise SystemExit(f"--task {clash}: set by the evaluator's own options")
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
                    **(bench_overrides or {}),
                )
                task = BenchTask(cfg, schedule=queues)
                obs = task.get_observations()
                if policy == "scripted":
                    expert = ScriptedExpert(task.num_envs, task.num_grasps, ExpertConfig(**(expert_overrides or {})))
                elif teacher is None:  # one model for every round: it does not depend on the worlds
                    expert = teacher = TeacherPolicy(policy_checkpoint, obs)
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


def _check_args(args: argparse.Namespace) -> None:
    """Refuse what the parser's types and choices cannot see, before anything is imported or built: the physics on
    the device, the LLP checkpoint (missing, truncated, not a checkpoint; the ``config.json`` beside it unreadable),
    the benchmark's objects, levels and ``--out`` folder (it must be empty unless ``--overwrite``). Sets
    ``args.physics`` (resolved) and ``args.objects_arg`` (a split or a tuple of YCB ids).

    Raises:
        UsageError: naming the argument or file.
    """
    args.physics = checked_physics(args.physics, "cpu")
    bench = args.stage == "bench"
    if not bench and (args.expert or args.task):
        raise UsageError("--expert and --task are options of the benchmark (--stage bench)")
    if bench and args.episodes is not None:
        raise UsageError(
            "--episodes is the LLP evaluation's; the benchmark runs --episodes-per-object episodes of every "
            "(level, object) pair"
        )
    ckpt = args.checkpoint or (BENCH_LLP_CHECKPOINT if bench else DEFAULT_LLP_CHECKPOINT)
    checkpoint_file(ckpt)
    if ckpt.with_name("config.json").exists():
        json_file(ckpt.with_name("config.json"), "the checkpoint's training config")
    if not bench:
        return
    bad = [lv for lv in args.levels if lv not in (0, 1, 2, 3, 4)]
    if bad:
        raise UsageError(f"--levels: unknown level(s) {bad}; valid are 0 (static), 1, 2, 3, 4")
    if args.platform_distance < 0.5:
        raise UsageError(
            f"--platform-distance must be >= 0.5 m (the robot's half length), got {args.platform_distance}"
        )
    if len(args.objects) == 1 and args.objects[0] in ("seen", "unseen", "all"):
        args.objects_arg = args.objects[0]
    else:
        from dqwarp.objects import get_object

        args.objects_arg = object_ids(args.objects)
        splits = sorted({get_object(o).split for o in args.objects_arg})
        if len(splits) > 1:
            raise UsageError(f"--objects {' '.join(args.objects_arg)} mix the splits {splits}: pass ids of one split")
    if args.out is None:
        raise UsageError("--out DIR is required for the benchmark")
    empty_folder(args.out, "--out", overwrite=args.overwrite)


@cli_main("eval")
def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser("eval", description=__doc__.splitlines()[0])
    ap.add_argument("--stage", choices=("llp", "bench"), default="bench", help="what to evaluate")
    ap.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help=f"llp: the LLP checkpoint (default {DEFAULT_LLP_CHECKPOINT}); bench with --policy scripted: the LLP "
        f"(default the pinned {BENCH_LLP_CHECKPOINT}); bench with --policy teacher: the teacher's model_<it>.pt (the "
        "LLP is the one its run trained on, named in its config.json)",
    )
    ap.add_argument(
        "--episodes",
        type=at_least(1),
        default=None,
        help="llp: episodes of 10 s (default 256); bench: use --episodes-per-object",
    )
    ap.add_argument(
        "--episodes-per-object",
        type=at_least(1),
        default=1,
        help="bench: episodes per (level, object) pair, per split and seed (the schedule's unit)",
    )
    ap.add_argument("--num-envs", type=at_least(1), default=None, help="parallel worlds (default: llp 64, bench 32)")
    ap.add_argument("--seed", type=int, default=0, help="llp: seed of terrain, commands and resets")
    ap.add_argument(
        "--policy",
        choices=("scripted", "teacher"),
        default="scripted",
        help="bench: 'scripted' (the privileged expert) or 'teacher' (a trained teacher, --checkpoint PATH)",
    )
    ap.add_argument("--levels", type=int, nargs="+", default=[1, 2, 3, 4], help="bench: platform levels (0-4)")
    ap.add_argument(
        "--objects",
        nargs="+",
        default=["seen"],
        help="bench: object split (seen, unseen, all) or YCB ids of one split (a diagnostic subset)",
    )
    ap.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=list(REPORTING_SEEDS),
        help="bench: seeds (mean and std over them); tables use reporting seeds >= 100, tuning seeds 0-99",
    )
    ap.add_argument("--out", type=Path, default=None, help="bench: output folder for results.{json,md,csv} and plots")
    ap.add_argument(
        "--overwrite", action="store_true", help="bench: write into an --out folder that already holds files"
    )
    ap.add_argument("--terrain", choices=("flat", "rough"), default="rough", help="terrain")
    ap.add_argument(
        "--platform-distance",
        type=float,
        default=2.0,
        help="bench: platform start ahead of the robot [m]; the benchmark's 2, closer isolates grasping (diagnostic)",
    )
    ap.add_argument(
        "--harness",
        action="store_true",
        help="bench: hold the trunk still with a PD wrench, leaving only the grasp (diagnostic, not the benchmark)",
    )
    ap.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a field of the low-level task (LocomotionConfig; JSON value; a diagnostic: llp, on top of the "
        "checkpoint's trained fields, e.g. --set motor_strength=[1.3,1.3]; bench, of the benchmark's low-level task)",
    )
    ap.add_argument(
        "--expert",
        action="append",
        metavar="KEY=VALUE",
        help="bench: override a scripted-expert field (dqwarp.policies.scripted.ExpertConfig; JSON value)",
    )
    ap.add_argument(
        "--task",
        action="append",
        metavar="KEY=VALUE",
        help="bench: override a field of the benchmark task (dqwarp.tasks.dqbench.BenchConfig; JSON value), e.g. "
        "--task gripper_open=-1.0",
    )
    ap.add_argument("--json", type=Path, default=None, help="write the report here")
    add_physics_argument(ap)
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--verbose", action="store_true", help="Warp's start-up and module-load log")
    args = ap.parse_args(argv)
    _check_args(args)
    from dqwarp.warp_setup import init_warp

    init_warp(verbose=args.verbose)
    if args.stage == "bench":
        return _main_bench(args)
    from dqwarp.tasks.locomotion import LocomotionConfig
    from dqwarp.train import parse_overrides

    overrides = parse_overrides(args.set, LocomotionConfig)
    episodes = 256 if args.episodes is None else args.episodes
    report = evaluate_llp(
        args.checkpoint or DEFAULT_LLP_CHECKPOINT,
        episodes=episodes,
        num_envs=args.num_envs or 64,
        seed=args.seed,
        terrain=args.terrain,
        overrides=overrides,
        physics=args.physics,
        progress=not args.no_progress,
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1, default=str) + "\n")
    # the per-episode sums (768 numbers for 256 episodes) only in the file
    print(json.dumps({k: v for k, v in report.items() if k != "per_episode"}, indent=1, default=str))
    return 0


def _main_bench(args) -> int:
    import subprocess
    import time

    from dqwarp.metrics import summarize, write_reports

    objects = args.objects_arg  # checked by _check_args
    from dqwarp.policies.scripted import ExpertConfig
    from dqwarp.tasks.dqbench import BenchConfig
    from dqwarp.tasks.locomotion import LocomotionConfig
    from dqwarp.train import parse_overrides

    expert_overrides = parse_overrides(args.expert, ExpertConfig, flag="--expert")
    low_overrides = parse_overrides(args.set, LocomotionConfig)
    bench_overrides = parse_overrides(args.task, BenchConfig, flag="--task")
    t0 = time.time()
    # provenance taken before the run (commits and edits made during a long run are not the figures' code)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO)
    # tracked files changed since the commit (the figures are then not the commit's)
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, cwd=REPO
    )
    policy_checkpoint = None
    llp_arg = args.checkpoint
    if args.policy == "teacher":
        from dqwarp.policies.teacher import teacher_run_config

        if args.checkpoint is None:
            raise SystemExit("--policy teacher needs --checkpoint PATH (a model_<it>.pt of a teacher run)")
        if expert_overrides:
            raise SystemExit("--expert changes the scripted expert; it does not apply to --policy teacher")
        try:
            run_cfg = teacher_run_config(args.checkpoint)
        except (FileNotFoundError, ValueError) as e:
            raise SystemExit(f"--checkpoint: {e}") from None
        policy_checkpoint = args.checkpoint
        trained_llp = run_cfg["task"].get("llp_checkpoint")
        llp_arg = Path(trained_llp) if trained_llp else None
    llp = Path(llp_arg or BENCH_LLP_CHECKPOINT)
    llp_sha = _sha256(llp) if llp.is_file() else None
    records = evaluate_bench(
        args.policy,
        levels=tuple(args.levels),
        objects=objects,
        episodes_per_object=args.episodes_per_object,
        seeds=tuple(args.seeds),
        num_envs=args.num_envs or 32,
        llp_checkpoint=llp_arg,
        platform_distance=args.platform_distance,
        terrain=args.terrain,
        harness=args.harness,
        low_overrides=low_overrides,
        expert_overrides=expert_overrides,
        bench_overrides=bench_overrides,
        physics=args.physics,
        policy_checkpoint=policy_checkpoint,
        progress=not args.no_progress,
    )
    summary = summarize(records)
    meta = {
        "command": "python -m dqwarp.eval " + " ".join(sys.argv[1:]),
        "commit": (commit.stdout.strip() or "unknown") + (" (modified)" if dirty.stdout.strip() else ""),
        "policy": args.policy,
        "policy_checkpoint": str(policy_checkpoint) if policy_checkpoint else None,
        "policy_checkpoint_sha256": _sha256(Path(policy_checkpoint)) if policy_checkpoint else None,
        "llp_checkpoint": str(llp),
        "llp_checkpoint_sha256": llp_sha,
        "platform_distance_m": args.platform_distance,
        "terrain": args.terrain,
        "harness": args.harness,
        "episodes_per_object": args.episodes_per_object,
        "num_envs": args.num_envs or 32,
        "tuning_seeds_used": sorted(sd for sd in args.seeds if sd < min(REPORTING_SEEDS)),
        "low_overrides": low_overrides,
        "physics": args.physics,
        "expert_overrides": expert_overrides,
        "bench_overrides": bench_overrides,
        "wall_s": round(time.time() - t0, 1),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    paths = write_reports(summary, args.out, title=f"DQ-Bench, policy {args.policy}", meta=meta, records=records)
    print(json.dumps({k: str(v) for k, v in paths.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

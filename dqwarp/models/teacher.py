"""The privileged teacher (DQ-Net's high-level policy) as rsl-rl models: actor and critic, one class.

``GFMTeacher`` is an rsl-rl ``MLPModel`` (``rsl_rl/models/mlp_model.py``) plugged in by ``class_name``
(``"dqwarp.models.teacher:GFMTeacher"``) for both the PPO ``actor`` (with a ``distribution_cfg``) and the ``critic``
(without), each with its **own** feature encoder and GFM (as the authors' code: ``reference/TEACHER_STUDENT.md`` 2.5,
2.6). Its input, from the DQ-Bench task's observation groups (``dqwarp/tasks/dqbench.py``, ``docs/dqbench.md``):

=================  ============  ==============================================================================
group              shape         used as
=================  ============  ==============================================================================
``teacher``        (N, 86)       state: object position (0:3) and quaternion (3:7, x y z w), object linear (7:10)
                                 and angular (10:13) velocity, platform position (13:16), base linear velocity
                                 (16:19), ``proprio`` (19:86, which ends with the last action). Object pose 0:7
                                 is also the GFM query's pose (as 6-D: position + rpy).
``grasps``         (N, 30 * 11)  the K = 30 bank grasps re-posed with the object's current pose, robot frame:
                                 position (3), approach axis (3), closing axis (3), valid (1), width (1). The GFM
                                 reads them as 6-D poses (position + rpy) with the valid flag as its mask; the
                                 width is not used (the paper's 6-D grasp).
``object_feature`` (N, 1024)     the object's PointNet feature (``dqwarp.models.pointnet``).
=================  ============  ==============================================================================

Forward: ``latent = [norm(state), enc(norm(feature)), GFM(enc(norm(feature)), norm(pose6), norm(grasps6), valid)]``
-> MLP head ``hidden_dims`` (512, 256, 128), ELU -> 9 action means (actor; Gaussian with a learned std from
``distribution_cfg``) or 1 value (critic). ``enc`` is Linear(1024 -> 512) ELU Linear(512 -> 128). With
``obs_normalization`` each input has its own running normaliser (rsl-rl's ``EmpiricalNormalization``, updated once
per iteration by PPO): the state columns, the feature, the object pose, and the grasps (one normaliser shared by all
candidates, so the model stays invariant to their order; only valid ones update it). The authors normalised every
input too (skrl's RunningStandardScaler on the whole observation).

Variants are configurations of this one model (:data:`TEACHER_VARIANTS`, :func:`teacher_train_cfg`):

``use_own_actions=False`` (any variant) leaves out the policy's own previous outputs (:data:`OWN_ACTIONS`: gripper
and base commands, last action; 12 columns), which the authors' input has: an option for behaviour cloning, whose
clones can copy them (``docs/teacher.md``); the MLP inputs below are the authors' (with them).

* ``dq``: the full teacher. MLP input 86 + 128 + 6 = 220.
* ``no_gfm`` (DQ-Net w/o GFM): ``use_gfm=False``; no GFM, and the ``grasps`` group must not be in the model's
  observation set (``obs_groups`` actor / critic = [teacher, object_feature]). MLP input 86 + 128 = 214.
* ``no_vel`` (DQ-Net w/o vel): ``use_object_velocity=False``; the object's linear and angular velocity columns
  (``teacher`` 7:13, the 6-DoF velocity the paper names) are dropped from the state before normalisation, in actor
  and critic alike. The task is unchanged (the columns are still observed and stored); only the model's input
  selection differs. MLP input 80 + 128 + 6 = 214.
* ``vbc_d`` (the VBC-D baseline teacher, ``reference/TEACHER_STUDENT.md`` 1.8): VBC's observation, trained with DQ's
  rewards and yaw limit: no GFM and no grasp candidates, no object velocity, and no platform position
  (``use_platform_position=False``: ``teacher`` 13:16, which VBC's static table did not have). MLP input
  86 - 6 - 3 + 128 = 205.

The task fills the ``object_feature`` group with each world's row of
``dqwarp.models.pointnet.load_object_features(task.object_ids)`` (once, at construction: a world keeps its object).

Export: :meth:`GFMTeacher.as_jit` / :meth:`GFMTeacher.as_onnx` return modules taking the three groups as explicit
tensors ``(teacher, grasps, object_feature)`` (rsl-rl's own export copies only a normaliser and the MLP, which does
not fit a custom latent).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import torch
from rsl_rl.models import MLPModel
from rsl_rl.modules import MLP, EmpiricalNormalization
from rsl_rl.utils import resolve_class
from tensordict import TensorDict
from torch import nn

from dqwarp.models.gfm import (
    GRASP_FEATURES,
    GraspFusion,
    frame_from_axes,
    grasp_pose6,
    grasp_pose6_goal_frame,
    pose6_from_pose7,
    pose6_goal_frame,
    quat_to_matrix,
    rotation_vector,
    rpy_to_matrix,
)

__all__ = [
    "CLASS_NAME",
    "GRASP_FRAMES",
    "OBJECT_POSE",
    "OBJECT_VELOCITY",
    "OWN_ACTIONS",
    "PLATFORM_POSITION",
    "PROPRIO_OWN_ACTIONS",
    "PROPRIO_STATE_DIM",
    "OutputScale",
    "PhaseHeads",
    "TEACHER_STATE_DIM",
    "TEACHER_VARIANTS",
    "GFMTeacher",
    "TeacherModelConfig",
    "TeacherInput",
    "make_head",
    "make_teacher_model_cfg",
    "select_phase",
    "teacher_latent_layout",
    "teacher_obs_groups",
    "teacher_state_columns",
    "teacher_train_cfg",
]

CLASS_NAME = "dqwarp.models.teacher:GFMTeacher"
"""The ``class_name`` of the teacher in rsl-rl configs."""
TEACHER_STATE_DIM = 86
"""Width of the task's ``teacher`` group (``dqwarp.kernels.dqbench.TEACHER_DIM``)."""
OBJECT_POSE = slice(0, 7)
"""Columns of the object's pose in the ``teacher`` group: position (3) [m], quaternion (4, x y z w)."""
OBJECT_VELOCITY = slice(7, 13)
"""Columns of the object's velocity in the ``teacher`` group: linear (3) [m/s], angular (3) [rad/s]."""
PLATFORM_POSITION = slice(13, 16)
"""Columns of the platform's position [m] in the ``teacher`` group (robot frame)."""
PROPRIO_STATE_DIM = 67
"""Width of the task's ``proprio`` group, the last columns of ``teacher`` (``dqwarp.kernels.dqbench.PROPRIO_DIM``)."""
PROPRIO_OWN_ACTIONS = (14, 15, 16, *range(58, 67))
"""Columns of the ``proprio`` group that repeat the policy's own previous outputs: the gripper command (14), the
base commands (15:17) and the last action (58:67)."""
OWN_ACTIONS = tuple(TEACHER_STATE_DIM - PROPRIO_STATE_DIM + c for c in PROPRIO_OWN_ACTIONS)
"""The same columns in the ``teacher`` group: the gripper command (33), the base commands (34:36) and the last
action (77:86)."""


@dataclass(frozen=True, kw_only=True)
class TeacherModelConfig:
    """Settings of :class:`GFMTeacher` (the keyword arguments of its rsl-rl config besides ``class_name``).

    Attributes:
        hidden_dims: MLP head widths.
        activation: MLP head and feature encoder activation (rsl-rl name).
        obs_normalization: running normalisers on the inputs (see the module docstring).
        distribution_cfg: rsl-rl output distribution (actor); ``None`` for the critic.
        state_group: observation group of the privileged state.
        grasp_group: observation group of the grasp candidates.
        feature_group: observation group of the object feature.
        use_gfm: with the GFM and the grasp candidates (``False``: the w/o GFM ablation).
        use_object_velocity: keep the object velocity columns (``False``: the w/o vel ablation).
        use_platform_position: keep the platform position columns (``False``: VBC-D's observation).
        use_own_actions: keep the columns that repeat the policy's previous outputs (:data:`OWN_ACTIONS`; ``False``
            drops them, an option against the copycat shortcut of behaviour cloning).
        feature_hidden_dim: hidden width of the feature encoder (512).
        feature_dim: output width of the feature encoder (128).
        gfm_embed_dim: query / key / value width (64).
        gfm_out_dim: fused grasp width (6).
        scaled_attention: divide the GFM logits by sqrt(gfm_embed_dim) (the code) instead of none (the paper).
        grasp_frame: the frame of the 6-D poses the GFM reads (the object's and the candidates'): ``"robot"``
            (position and rpy in the robot frame, the paper's), ``"goal"`` (relative to the EE goal: the position
            less the goal's, robot frame, and the rotation vector of ``R_goal^T R``, goal frame; the goal from the
            state's ``T_GOAL_POS`` and ``T_GOAL_RPY`` columns), the frame in which the task's ``rot_frame="goal"``
            turns the goal: the turn to a candidate is then its pose's last three numbers; or ``"mixed"``: the
            query and keys read the robot-frame poses (in which the expert's preference for top-down grasps is
            linear), the values the goal-frame ones (what the step to the chosen grasp needs).
        pose_repr: how the GFM's poses give an orientation: ``"euler"`` (the paper's 6-D pose: rpy in the robot
            frame, the rotation vector in the goal frame) or ``"axes"``: the position (or with
            ``grasp_frame="goal"`` its offset from the goal), the rotation's x and z axes in the robot frame (for a
            grasp its approach and closing axes, in which the pre-grasp offset is linear; the continuous
            representation of Zhou et al. 2019), and with ``grasp_frame="goal"`` also the rotation vector of
            ``R_goal^T R`` (the turn): 9 or 12 numbers instead of 6.
    """

    hidden_dims: tuple[int, ...] = (512, 256, 128)
    activation: str = "elu"
    obs_normalization: bool = True
    distribution_cfg: dict | None = None
    state_group: str = "teacher"
    grasp_group: str = "grasps"
    feature_group: str = "object_feature"
    use_gfm: bool = True
    use_object_velocity: bool = True
    use_platform_position: bool = True
    use_own_actions: bool = True
    feature_hidden_dim: int = 512
    feature_dim: int = 128
    gfm_embed_dim: int = 64
    gfm_out_dim: int = 6
    scaled_attention: bool = False
    grasp_frame: str = "robot"
    pose_repr: str = "euler"
    ee_offset: bool = False
    phase_heads: int = 0
    output_scale: tuple[float, ...] = ()

    def __post_init__(self):
        if self.grasp_frame not in GRASP_FRAMES:
            raise ValueError(f"grasp_frame must be one of {GRASP_FRAMES}, got {self.grasp_frame!r}")
        if self.pose_repr not in POSE_REPRS:
            raise ValueError(f"pose_repr must be one of {POSE_REPRS}, got {self.pose_repr!r}")
        if self.pose_repr == "axes" and self.grasp_frame == "mixed":
            raise ValueError("pose_repr='axes' holds both frames; use it with grasp_frame 'robot' or 'goal'")
        if self.ee_offset and self.pose_repr != "axes":
            raise ValueError("ee_offset is part of pose_repr='axes'")
        if self.phase_heads < 0 or self.phase_heads == 1:
            raise ValueError(f"phase_heads must be 0 (one output layer) or at least 2, got {self.phase_heads}")
        if self.phase_heads and self.distribution_cfg is None:
            raise ValueError("phase_heads is an actor option (its logits are fitted to the expert's phase)")
        if any(not f > 0.0 for f in self.output_scale):
            raise ValueError(f"output_scale factors must be positive, got {self.output_scale}")


GRASP_FRAMES = ("robot", "goal", "mixed")
"""Values of ``TeacherModelConfig.grasp_frame``."""
POSE_REPRS = ("euler", "axes")
"""Values of ``TeacherModelConfig.pose_repr``."""


TEACHER_VARIANTS: dict[str, dict] = {
    "dq": {},
    "no_gfm": {"use_gfm": False},
    "no_vel": {"use_object_velocity": False},
    "vbc_d": {"use_gfm": False, "use_object_velocity": False, "use_platform_position": False},
}
"""Model overrides of the teacher variants (the paper's DQ-Net, its two ablations and the VBC-D baseline)."""

ACTOR_DISTRIBUTION = {"class_name": "GaussianDistribution", "init_std": 1.0, "std_type": "log"}
"""The actor's output distribution: the authors' log-std parameter initialised at 0 (std 1)."""


def make_teacher_model_cfg(role: str, variant: str = "dq", **overrides) -> dict:
    """The rsl-rl model config (``class_name`` + keyword arguments) of the teacher's actor or critic.

    Args:
        role: ``"actor"`` (with :data:`ACTOR_DISTRIBUTION`) or ``"critic"`` (no distribution).
        variant: a key of :data:`TEACHER_VARIANTS`.
        **overrides: :class:`TeacherModelConfig` fields.

    Raises:
        ValueError: for an unknown role or variant.
        TypeError: for an unknown field.
    """
    if role not in ("actor", "critic"):
        raise ValueError(f"role must be 'actor' or 'critic', got {role!r}")
    if variant not in TEACHER_VARIANTS:
        raise ValueError(f"unknown teacher variant {variant!r}; valid: {', '.join(TEACHER_VARIANTS)}")
    base = {"distribution_cfg": dict(ACTOR_DISTRIBUTION)} if role == "actor" else {}
    cfg = TeacherModelConfig(**{**base, **TEACHER_VARIANTS[variant], **overrides})
    return {"class_name": CLASS_NAME, **dataclasses.asdict(cfg)}


def _groups(cfg: TeacherModelConfig) -> list[str]:
    """The observation groups a configuration reads."""
    return (
        [cfg.state_group, cfg.grasp_group, cfg.feature_group] if cfg.use_gfm else [cfg.state_group, cfg.feature_group]
    )


def teacher_obs_groups(variant: str = "dq") -> dict[str, list[str]]:
    """rsl-rl ``obs_groups`` of a variant: the same list for actor and critic."""
    groups = _groups(TeacherModelConfig(**TEACHER_VARIANTS[variant]))
    return {"actor": list(groups), "critic": list(groups)}


def teacher_train_cfg(variant: str = "dq", **algorithm) -> dict:
    """An rsl-rl ``OnPolicyRunner`` config of the teacher with the authors' PPO settings (``TEACHER_STUDENT.md``
    3.3, 3.9), for a variant; ``algorithm`` overrides PPO keys."""
    return {
        "num_steps_per_env": 24,
        "save_interval": 50,
        "obs_groups": teacher_obs_groups(variant),
        "actor": make_teacher_model_cfg("actor", variant),
        "critic": make_teacher_model_cfg("critic", variant),
        "algorithm": {
            "class_name": "PPO",
            "num_learning_epochs": 5,
            "num_mini_batches": 6,
            "learning_rate": 4.2e-4,
            "schedule": "adaptive",
            "desired_kl": 0.008,
            "clip_param": 0.2,
            "gamma": 0.99,
            "lam": 0.95,
            "value_loss_coef": 1.0,
            "entropy_coef": 0.0,
            "max_grad_norm": 1.0,
            "use_clipped_value_loss": True,
            **algorithm,
        },
    }


def teacher_state_columns(cfg: TeacherModelConfig) -> list[int]:
    """The columns of the ``teacher`` group a configuration keeps in its state (the variants drop some)."""
    dropped = set(range(OBJECT_VELOCITY.start, OBJECT_VELOCITY.stop)) if not cfg.use_object_velocity else set()
    if not cfg.use_platform_position:
        dropped |= set(range(PLATFORM_POSITION.start, PLATFORM_POSITION.stop))
    if not cfg.use_own_actions:
        dropped |= set(OWN_ACTIONS)
    return [c for c in range(TEACHER_STATE_DIM) if c not in dropped]


def teacher_latent_layout(cfg: TeacherModelConfig) -> tuple[list[int], int]:
    """The state columns a configuration keeps (:func:`teacher_state_columns`) and the width of its latent, the
    MLP head's input ``[norm(state), enc(feature), GFM]`` (:class:`TeacherInput`)."""
    columns = teacher_state_columns(cfg)
    return columns, len(columns) + cfg.feature_dim + (cfg.gfm_out_dim if cfg.use_gfm else 0)


def make_head(cfg: TeacherModelConfig, latent_dim: int, out_dim: int) -> nn.Module:
    """The teacher's MLP head on its latent: :class:`PhaseHeads` with ``phase_heads``, else rsl-rl's ``MLP``
    (``hidden_dims``, ``activation``), each times ``output_scale`` when set."""
    if cfg.phase_heads:
        return PhaseHeads(latent_dim, out_dim, cfg.phase_heads, cfg)
    mlp = MLP(latent_dim, out_dim, list(cfg.hidden_dims), cfg.activation)
    if cfg.output_scale:
        mlp.append(OutputScale(cfg.output_scale))
    return mlp


class TeacherInput(nn.Module):
    """Everything before the MLP head: input selection, normalisers, feature encoder and GFM.

    Args:
        state_columns: columns of the ``teacher`` group kept in the state.
        feature_in_dim: width of the object feature group (1024).
        num_grasps: K, candidates per object (30); 0 without GFM.
        cfg: the model settings.
    """

    def __init__(self, state_columns: list[int], feature_in_dim: int, num_grasps: int, cfg: TeacherModelConfig):
        super().__init__()
        self.register_buffer("state_columns", torch.tensor(state_columns, dtype=torch.long))
        self.num_grasps = num_grasps
        self.feature_in_dim = feature_in_dim
        self.grasp_features = GRASP_FEATURES
        self.goal_frame = cfg.grasp_frame == "goal"
        self.mixed_frame = cfg.grasp_frame == "mixed"
        self.axes = cfg.pose_repr == "axes"
        self.ee_offset = cfg.ee_offset
        dim = (12 if self.goal_frame else 9) + (3 if cfg.ee_offset else 0) if self.axes else 6
        norm = cfg.obs_normalization
        self.state_normalizer = EmpiricalNormalization(len(state_columns)) if norm else nn.Identity()
        self.feature_normalizer = EmpiricalNormalization(feature_in_dim) if norm else nn.Identity()
        self.feature_encoder = MLP(feature_in_dim, cfg.feature_dim, [cfg.feature_hidden_dim], cfg.activation)
        self.gfm: GraspFusion | None = None
        if cfg.use_gfm:
            self.gfm = GraspFusion(
                feature_dim=cfg.feature_dim,
                pose_dim=dim,
                grasp_dim=dim,
                embed_dim=cfg.gfm_embed_dim,
                out_dim=cfg.gfm_out_dim,
                scaled=cfg.scaled_attention,
            )
        gfm_norm = norm and cfg.use_gfm
        self.pose_normalizer = EmpiricalNormalization(dim) if gfm_norm else nn.Identity()
        self.grasp_normalizer = EmpiricalNormalization(dim) if gfm_norm else nn.Identity()
        self.value_normalizer = EmpiricalNormalization(6) if gfm_norm and self.mixed_frame else nn.Identity()
        self.latent_dim = len(state_columns) + cfg.feature_dim + (cfg.gfm_out_dim if cfg.use_gfm else 0)

    def forward(self, state: torch.Tensor, grasps: torch.Tensor, feature: torch.Tensor) -> torch.Tensor:
        """The MLP head's input (B, latent_dim) from the raw groups ``teacher`` (B, 86), ``grasps`` (B, K * 11)
        (ignored without GFM) and ``object_feature`` (B, 1024)."""
        return self.latent_and_attention(state, grasps, feature)[0]

    def latent_and_attention(
        self, state: torch.Tensor, grasps: torch.Tensor, feature: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The MLP head's input (B, latent_dim) and the GFM's attention weights (B, K) (``None`` without GFM), from
        one pass over the raw groups (as :meth:`forward`)."""
        s = self.state_normalizer(state.index_select(-1, self.state_columns))
        f = self.feature_encoder(self.feature_normalizer(feature))
        if self.gfm is None:
            return torch.cat([s, f], -1), None
        pose, g6, valid = self._poses(state, grasps)
        values: torch.Tensor | None = None
        if self.mixed_frame:
            values = self.value_normalizer(self._goal_poses(state, grasps)[1])
        fused, alpha = self.gfm(f, self.pose_normalizer(pose), self.grasp_normalizer(g6), valid, values)
        return torch.cat([s, f, fused], -1), alpha

    def _poses(self, state: torch.Tensor, grasps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The object's pose (B, D), the candidates' (B, K, D) and their valid mask (B, K), unnormalised (D = 6, or
        9 / 12 with ``pose_repr="axes"``)."""
        if self.axes:
            return self._axes_poses(state, grasps)
        if self.goal_frame:
            return self._goal_poses(state, grasps)
        g6, valid = grasp_pose6(grasps.reshape(grasps.shape[0], self.num_grasps, self.grasp_features))
        return pose6_from_pose7(state[:, 0:7]), g6, valid

    def _goal_poses(self, state: torch.Tensor, grasps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """As :meth:`_poses`, relative to the EE goal (``grasp_frame="goal"``)."""
        g = grasps.reshape(grasps.shape[0], self.num_grasps, self.grasp_features)
        goal_pos = state[:, 26:29]  # kb.T_GOAL_POS, kb.T_GOAL_RPY (literals for TorchScript)
        goal_rot = rpy_to_matrix(state[:, 29:32])
        g6, valid = grasp_pose6_goal_frame(g, goal_pos, goal_rot)
        return pose6_goal_frame(state[:, 0:7], goal_pos, goal_rot), g6, valid

    def _axes_poses(self, state: torch.Tensor, grasps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """As :meth:`_poses` with ``pose_repr="axes"``: position (or offset from the goal), robot-frame x and z axes,
        and in the goal frame the rotation vector of ``R_goal^T R``."""
        g = grasps.reshape(grasps.shape[0], self.num_grasps, self.grasp_features)
        ax, az = g[..., 3:6], g[..., 6:9]
        rot_g = frame_from_axes(ax, az)  # (B, K, 3, 3)
        rot_o = quat_to_matrix(state[:, 3:7])  # (B, 3, 3)
        pos_g, pos_o = g[..., 0:3], state[:, 0:3]
        pose = torch.cat([pos_o, rot_o[..., 0], rot_o[..., 2]], -1)
        cand = torch.cat([pos_g, ax, az], -1)
        if self.goal_frame:
            goal_pos = state[:, 26:29]  # kb.T_GOAL_POS, kb.T_GOAL_RPY
            goal_rot_t = rpy_to_matrix(state[:, 29:32]).transpose(-1, -2)
            pose = torch.cat([pos_o - goal_pos, pose[:, 3:], rotation_vector(goal_rot_t @ rot_o)], -1)
            turn = rotation_vector(goal_rot_t[:, None] @ rot_g)
            cand = torch.cat([pos_g - goal_pos[:, None], cand[..., 3:], turn], -1)
        if self.ee_offset:
            ee_pos = state[:, 19:22]  # kb.T_EE_POS
            pose = torch.cat([pose, pos_o - ee_pos], -1)
            cand = torch.cat([cand, pos_g - ee_pos[:, None]], -1)
        return pose, cand, g[..., 9] > 0.5

    @torch.jit.unused
    def update_normalization(self, state: torch.Tensor, grasps: torch.Tensor, feature: torch.Tensor) -> None:
        """Update the running normalisers from a batch of raw groups (no-op without normalisation)."""
        if isinstance(self.state_normalizer, EmpiricalNormalization):
            self.state_normalizer.update(state.index_select(-1, self.state_columns))
            self.feature_normalizer.update(feature)
        if isinstance(self.pose_normalizer, EmpiricalNormalization):
            pose, g6, valid = self._poses(state, grasps)
            self.pose_normalizer.update(pose)
            if bool(valid.any()):
                self.grasp_normalizer.update(g6[valid])
                if self.mixed_frame:
                    self.value_normalizer.update(self._goal_poses(state, grasps)[1][valid])


class GFMTeacher(MLPModel):
    """DQ-Net's teacher actor or critic (see the module docstring), an rsl-rl model.

    Constructed by rsl-rl as ``GFMTeacher(obs, obs_groups, obs_set, output_dim, **cfg)``, where ``cfg`` holds
    :class:`TeacherModelConfig` fields. ``MLPModel.__init__`` is not called: it builds one normaliser over the
    concatenated groups, which does not fit; this class sets the same members (``obs_groups``, ``obs_dim``,
    ``distribution``, ``mlp``) and inherits ``forward`` and the distribution API.

    Raises:
        ValueError: if the observation set does not hold exactly the groups the configuration needs, or a group has
            the wrong shape.
    """

    def __init__(self, obs: TensorDict, obs_groups: dict[str, list[str]], obs_set: str, output_dim: int, **kwargs):
        nn.Module.__init__(self)
        cfg = TeacherModelConfig(**kwargs)
        self.cfg = cfg
        groups = list(obs_groups[obs_set])
        needed = _groups(cfg)
        if sorted(groups) != sorted(needed):
            raise ValueError(
                f"observation set {obs_set!r} must hold exactly {needed} (use_gfm={cfg.use_gfm}), got {groups}"
            )
        for name in groups:
            if obs[name].dim() != 2:
                raise ValueError(f"group {name!r} must be (N, D), got {tuple(obs[name].shape)}")
        if obs[cfg.state_group].shape[-1] != TEACHER_STATE_DIM:
            raise ValueError(f"group {cfg.state_group!r} must have {TEACHER_STATE_DIM} columns")
        num_grasps = 0
        if cfg.use_gfm:
            width = obs[cfg.grasp_group].shape[-1]
            if width % GRASP_FEATURES:
                raise ValueError(f"group {cfg.grasp_group!r} width {width} is not a multiple of {GRASP_FEATURES}")
            num_grasps = width // GRASP_FEATURES
        self.obs_groups = groups
        self.obs_dim = sum(obs[name].shape[-1] for name in groups)
        self.obs_normalization = cfg.obs_normalization
        self.input = TeacherInput(teacher_state_columns(cfg), obs[cfg.feature_group].shape[-1], num_grasps, cfg)
        if cfg.distribution_cfg is not None:
            dist_class, dist_cfg = resolve_class(cfg.distribution_cfg)
            self.distribution = dist_class(output_dim, **dist_cfg)
            mlp_output_dim = self.distribution.input_dim
        else:
            self.distribution = None
            mlp_output_dim = output_dim
        if cfg.output_scale and len(cfg.output_scale) != mlp_output_dim:
            raise ValueError(f"output_scale needs {mlp_output_dim} factors (one per output), got {cfg.output_scale}")
        self.mlp = make_head(cfg, self._get_latent_dim(), mlp_output_dim)
        if self.distribution is not None:
            self.distribution.init_mlp_weights(self.mlp)

    def export_inputs(self, obs: TensorDict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The groups as the exported model (:meth:`as_jit`) takes them: ``teacher`` (B, 86), ``grasps`` (B, K * 11;
        (B, 0) without GFM), ``object_feature`` (B, 1024)."""
        c = self.cfg
        state = obs[c.state_group]
        grasps = obs[c.grasp_group] if c.use_gfm else state[:, :0]
        return state, grasps, obs[c.feature_group]

    def get_latent(self, obs: TensorDict, masks: torch.Tensor | None = None, hidden_state=None) -> torch.Tensor:
        """The MLP head's input (B, latent_dim) from the observation groups."""
        return self.input(*self.export_inputs(obs))

    def attention_weights(self, obs: TensorDict) -> torch.Tensor:
        """The GFM's weights over the candidates (B, K).

        Raises:
            RuntimeError: without GFM.
        """
        return self.mean_and_attention(obs)[1]

    def mean_and_attention(self, obs: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
        """The deterministic output (B, output_dim) (the actor's mean action, as ``self(obs)``) and the GFM's
        weights over the candidates (B, K), from one pass over the input.

        Raises:
            RuntimeError: without GFM.
        """
        if not self.cfg.use_gfm:
            raise RuntimeError("this teacher has no GFM (use_gfm=False)")
        latent, alpha = self.input.latent_and_attention(*self.export_inputs(obs))
        out = self.mlp(latent)
        if self.distribution is not None:
            out = self.distribution.deterministic_output(out)
        assert alpha is not None
        return out, alpha

    def phase_outputs(self, obs: TensorDict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """With ``phase_heads``: every phase's output (B, P, output_dim) (the actor's mean under each phase), the
        phase logits (B, P) and the GFM's attention weights (B, K) (``None`` without GFM), from one pass.

        Raises:
            RuntimeError: without ``phase_heads``.
        """
        if not isinstance(self.mlp, PhaseHeads):
            raise RuntimeError("this teacher has one output layer (phase_heads=0)")
        latent, alpha = self.input.latent_and_attention(*self.export_inputs(obs))
        outs, logits = self.mlp.split(latent)
        if self.distribution is not None:
            b, p, d = outs.shape
            outs = self.distribution.deterministic_output(outs.reshape(b * p, d)).reshape(b, p, -1)
        return outs, logits, alpha

    def update_normalization(self, obs: TensorDict) -> None:
        """Update the input normalisers from a batch of observations (PPO calls it once per iteration)."""
        if self.obs_normalization:
            self.input.update_normalization(*self.export_inputs(obs))

    def _get_latent_dim(self) -> int:
        return self.input.latent_dim

    def as_jit(self) -> nn.Module:
        """A TorchScript-ready copy: ``forward(teacher, grasps, object_feature)`` -> deterministic output."""
        return _ExportTeacher(self)

    def as_onnx(self) -> nn.Module:
        """An ONNX-ready copy with ``get_dummy_inputs``, ``input_names`` and ``output_names``."""
        return _ExportTeacher(self)


class OutputScale(nn.Module):
    """Multiplies the last dimension by fixed factors (``TeacherModelConfig.output_scale``)."""

    def __init__(self, factors: tuple[float, ...]):
        super().__init__()
        self.register_buffer("factors", torch.tensor(factors, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.factors


class PhaseHeads(nn.Module):
    """The MLP head with one output layer per phase (``TeacherModelConfig.phase_heads``).

    The hidden layers (``hidden_dims``, ``activation``) are shared; the last layer has ``phases * out_dim +
    phases`` outputs: every phase's output and the phase logits. ``forward`` returns the output of the phase with
    the largest logit (B, out_dim), the same shape as a plain MLP head's, so that rsl-rl's forward, distribution and
    export use it unchanged; :meth:`split` gives all of them for the fit.

    Args:
        in_dim: latent width.
        out_dim: output width per phase.
        phases: P, at least 2.
        cfg: the model settings (``hidden_dims``, ``activation``).
    """

    def __init__(self, in_dim: int, out_dim: int, phases: int, cfg: TeacherModelConfig):
        super().__init__()
        self.out_dim = out_dim
        self.phases = phases
        self.mlp = MLP(in_dim, phases * out_dim + phases, list(cfg.hidden_dims), cfg.activation)
        self.scale = OutputScale(cfg.output_scale) if cfg.output_scale else nn.Identity()

    def split(self, latent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every phase's output (B, P, out_dim) (times ``output_scale``) and the phase logits (B, P)."""
        y = self.mlp(latent)
        n = self.phases * self.out_dim
        return self.scale(y[:, :n].reshape(-1, self.phases, self.out_dim)), y[:, n:]

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        """The most likely phase's output (B, out_dim)."""
        outs, logits = self.split(latent)
        return select_phase(outs, logits.argmax(-1))


def select_phase(outs: torch.Tensor, phase: torch.Tensor) -> torch.Tensor:
    """Each sample's output (B, D) of its ``phase`` (B,) from every phase's outputs ``outs`` (B, P, D)."""
    return outs.gather(1, phase[:, None, None].expand(-1, 1, outs.shape[-1])).squeeze(1)


class _ExportTeacher(nn.Module):
    """Deterministic export of a :class:`GFMTeacher`: explicit group tensors in, actions (or value) out."""

    is_recurrent: bool = False
    __jit_unused_properties__ = ["input_names", "output_names"]

    def __init__(self, model: GFMTeacher):
        super().__init__()
        self.input = copy.deepcopy(model.input)
        self.mlp = copy.deepcopy(model.mlp)
        if model.distribution is not None:
            self.deterministic_output = model.distribution.as_deterministic_output_module()
        else:
            self.deterministic_output = nn.Identity()
        self.widths = [TEACHER_STATE_DIM, self.input.num_grasps * GRASP_FEATURES, model.input.feature_in_dim]

    def forward(self, teacher: torch.Tensor, grasps: torch.Tensor, object_feature: torch.Tensor) -> torch.Tensor:
        """Actions (B, output_dim) from the groups ``teacher`` (B, 86), ``grasps`` (B, K * 11; (B, 0) without GFM)
        and ``object_feature`` (B, 1024)."""
        return self.deterministic_output(self.mlp(self.input(teacher, grasps, object_feature)))

    @torch.jit.export
    def reset(self) -> None:
        """No recurrent state."""
        pass

    def get_dummy_inputs(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Zero inputs (batch 1) for ONNX tracing."""
        return tuple(torch.zeros(1, w) for w in self.widths)

    @property
    def input_names(self) -> list[str]:
        """ONNX input names: the observation groups."""
        return ["teacher", "grasps", "object_feature"]

    @property
    def output_names(self) -> list[str]:
        """ONNX output names."""
        return ["actions"]

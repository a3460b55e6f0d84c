"""DSM: DQ-Net's dual-stream visual student, as an rsl-rl model (``class_name`` ``"dqwarp.models.dsm:DSMStudent"``).

The network of the paper's appendix ("Student policy network details"; the facts in
``reference/TEACHER_STUDENT.md`` 1.5 and 2.11), on dqwarp's observation groups:

* **Frame CNN**, shared by the 3 frames of both views: each frame is 2 channels (target mask, mask x normalised
  depth) of 54 x 96: Conv(2 -> 16, k5), MaxPool 2, ELU, Conv(16 -> 32, k3), ELU, flatten (32 x 23 x 44 = 32,384),
  Linear(-> 128), ELU, Linear(128 -> 64): one 64-D token per frame.
* **Per view a guided transformer** (wrist = the arm stream, base): the 3 frame tokens plus a sinusoidal temporal
  encoding, a token ``Linear(state -> 64)`` of the robot state prepended (no encoding on it), 2 post-norm encoder
  layers (d_model 64, 2 heads, feed-forward 2048 = PyTorch's default, as the original left it, ReLU, dropout 0.1);
  the output is the mean of the 3 visual output tokens.
* **Fusion**: ``[Linear(64 -> 64)(wrist), Linear(64 -> 64)(base), state]`` (64 + 64 + state dims), then the
  3-layer ELU head ``fusion -> 128 -> 64 -> 9`` (rsl-rl's ``MLP``, :attr:`mlp`).
* **Residual MLP** (the original code's, not in the paper; on by default because the paper's 5.37 M parameters
  include it): ``[fusion, head action] -> 128 -> 64 -> 9`` (ELU), added to the head's action. The original trained
  it only in a late phase (from 210,000 student timesteps, which the paper's 80,000-step run never reached); here
  it trains with the rest unless ``freeze_residual``.

Parameters with dqwarp's 67-D ``proprio`` (counted by hand in ``tests/test_models_student.py``): 5,369,643, of
which the frame CNN is 4,158,992 (its 32,384 x 128 layer alone 4,145,280). With the original's 61-D state the same
network has 5,367,339, the paper's 5.37 M.

Observation groups (the ``student`` set): exactly one 4-D image group, dqwarp's ``"images"`` (N, 12, 54, 96) of
:mod:`dqwarp.render`, channel ``(view * 3 + frame) * 2 + k`` (view 0 base, 1 wrist; frame 0 oldest; k 0 mask, 1
mask x depth / 3 m), so channels 0-5 are the base view and 6-11 the wrist view, each (3 frames, 2); and one or
more 1-D groups (``"proprio"`` (N, 67)), concatenated in the set's order into the robot state. The original
interleaved the views (even channels base); nothing here assumes that.

The output is the 9-D high-level action. The student's distribution defaults to a Gaussian with a fixed standard
deviation of 0.01 (:data:`FIXED_STD_DISTRIBUTION`): distillation's loss uses the deterministic output, so the
std gets no gradient; a tiny fixed one keeps rollouts near-deterministic and gives rsl-rl's runner the
``output_std`` it logs every iteration.

Export (:meth:`DSMStudent.as_jit`, :meth:`DSMStudent.as_onnx`, used by rsl-rl's runner ``export_policy_to_jit`` /
``export_policy_to_onnx``) returns modules that take the raw groups ``(state, images)`` and give the deterministic
action; rsl-rl's inherited versions would only copy the head.
"""

from __future__ import annotations

import copy
import math

import torch
from rsl_rl.models import MLPModel
from rsl_rl.modules import MLP
from rsl_rl.utils import unpad_trajectories
from tensordict import TensorDict
from torch import nn

from dqwarp.models.teacher import (
    OBJECT_POSE,
    OBJECT_VELOCITY,
    PLATFORM_POSITION,
    PROPRIO_OWN_ACTIONS,
    TEACHER_STATE_DIM,
)
from dqwarp.models.teacher import PROPRIO_STATE_DIM as PROPRIO_DIM

__all__ = [
    "ConvEncoder",
    "FIXED_STD_DISTRIBUTION",
    "IMAGE_FEATURES",
    "DSMEncoder",
    "DSMStudent",
    "ExportHead",
    "GuidedTransformer",
    "FRAME_ENCODERS",
    "IMAGE_CHANNELS",
    "ImageStudentModel",
    "KeypointEncoder",
    "STATE_PARTS",
    "StudentGroups",
    "TeacherHead",
    "resolve_student_groups",
]

VIEWS = 2
"""Camera views in the image group: 0 base, 1 wrist (``dqwarp.render``)."""
FRAMES = 3
"""Stacked frames per view, oldest first."""
MODALITIES = 2
"""Channels per frame: 0 target mask, 1 mask x normalised depth."""
IMAGE_CHANNELS = VIEWS * FRAMES * MODALITIES
"""Channels of the image group (12)."""
IMAGE_FEATURES = "image_features"
"""The key under which an observation batch may carry a student's image features in place of its images (the
output of :meth:`ImageStudentModel.encode_images`): the replay of a distillation with a frozen image encoder keeps
those rather than the images (:class:`dqwarp.distill.WarmupDistillation`'s ``encoder_steps``)."""
STATE_PARTS = {
    "object_position": (OBJECT_POSE.start, OBJECT_POSE.start + 3),
    "object_quaternion": (OBJECT_POSE.start + 3, OBJECT_POSE.stop),
    "object_velocity": (OBJECT_VELOCITY.start, OBJECT_VELOCITY.stop),
    "platform_position": (PLATFORM_POSITION.start, PLATFORM_POSITION.stop),
    "base_velocity": (PLATFORM_POSITION.stop, TEACHER_STATE_DIM - PROPRIO_DIM),
}
"""Columns [start, stop) of the ``teacher`` group that a student does not observe, by part
(``dqwarp.models.teacher``'s column constants; the base velocity, 16:19, sits between the platform and ``proprio``):
what a :class:`TeacherHead` estimates of the teacher's state."""
FRAME_ENCODERS = ("cnn", "keypoints")
"""The DSM's frame encoders: the paper's CNN (:class:`ConvEncoder`) and a spatial soft-argmax
(:class:`KeypointEncoder`, an option)."""

FIXED_STD_DISTRIBUTION = {
    "class_name": "GaussianDistribution",
    "init_std": 0.01,
    "std_type": "scalar",
    "learn_std": False,
}
"""The students' default output distribution: Gaussian, fixed std 0.01 (action units); rsl-rl copies it."""


class StudentGroups:
    """Which observation groups a student reads, split into the robot state and the image stack.

    Attributes:
        groups: all groups of the obs set, in the set's order.
        state_groups: the 1-D groups, concatenated in this order into the state.
        image_group: the one 4-D group, (N, 12, H, W).
        state_dim: width of the concatenated state.
        image_hw: (H, W) [pixels] of the image group.
    """

    def __init__(self, groups, state_groups, image_group, state_dim, image_hw):
        self.groups = groups
        self.state_groups = state_groups
        self.image_group = image_group
        self.state_dim = state_dim
        self.image_hw = image_hw


def resolve_student_groups(obs: TensorDict, obs_groups: dict[str, list[str]], obs_set: str) -> StudentGroups:
    """Split a student's obs set into its 1-D state groups and its one image group, validating the shapes.

    Args:
        obs: one observation ``TensorDict`` of the task (batch N).
        obs_groups: rsl-rl's resolved mapping of obs sets to groups.
        obs_set: the set this model reads (``"student"``).

    Returns:
        The split (:class:`StudentGroups`).

    Raises:
        ValueError: unless the set has exactly one (N, 12, H, W) group and at least one (N, D) group, and nothing
            else.
    """
    groups = list(obs_groups[obs_set])
    images = [g for g in groups if obs[g].dim() == 4]
    state = [g for g in groups if obs[g].dim() == 2]
    if len(images) != 1 or not state or len(images) + len(state) != len(groups):
        shapes = {g: tuple(obs[g].shape) for g in groups}
        raise ValueError(f"a student needs one (N, C, H, W) image group and 1-D state groups, got {shapes}")
    shape = tuple(obs[images[0]].shape[1:])
    if shape[0] != IMAGE_CHANNELS:
        raise ValueError(f"image group '{images[0]}' must have {IMAGE_CHANNELS} channels, got shape {shape}")
    state_dim = sum(int(obs[g].shape[-1]) for g in state)
    return StudentGroups(groups, state, images[0], state_dim, (int(shape[1]), int(shape[2])))


class ImageStudentModel(MLPModel):
    """An rsl-rl model whose inputs are 1-D state groups and one image group (shared by the students).

    The state (concatenated 1-D groups, less the policy's own previous outputs when ``use_own_actions`` is False:
    :data:`PROPRIO_OWN_ACTIONS` of ``"proprio"``) is what ``obs_normalizer`` normalises (off by default: the
    original fed raw inputs); the images are used as they are. ``distribution_cfg`` None gives
    :data:`FIXED_STD_DISTRIBUTION`. ``output_scale`` (one factor per output, e.g. the task's action ranges)
    multiplies the head's output, so that the last layer works in unit ranges
    (:class:`~dqwarp.models.teacher.OutputScale`, as the teacher's option).
    """

    def __init__(self, obs, obs_groups, obs_set, output_dim, hidden_dims, activation, obs_normalization, dist_cfg,
                 output_scale: tuple[float, ...] | list[float] = (), aux_group: str = "",
                 aux_columns: tuple[int, int] | list[int] = (0, 3), use_own_actions: bool = True,
                 phase_heads: int = 0, teacher_head: dict | None = None):
        """rsl-rl's ``MLPModel`` arguments (``dist_cfg`` is its ``distribution_cfg``), ``output_scale``,
        ``use_own_actions`` (False: the state leaves out the ``"proprio"`` columns :data:`PROPRIO_OWN_ACTIONS`, the
        policy's own previous outputs, as the teacher's option of that name), ``phase_heads`` (P >= 2: the head
        has one output layer per phase of the teacher and phase logits, as the teacher's option of that name; the
        action is the most likely phase's, and :meth:`phase_forward` gives a chosen phase's for the fit), and the
        ``teacher_head`` (the teacher's actor config: the head is the teacher's, frozen, on an estimate of its latent,
        :class:`TeacherHead`; ``phase_heads`` must then be 0, the teacher's are used), and the
        auxiliary target: with ``aux_group`` (a group of ``obs``, e.g. the teacher's ``"teacher"``, whose columns
        ``aux_columns`` = [start, stop) are the object's position in the robot frame [m]) a linear head on the
        latent predicts those columns while training, and :attr:`aux_loss` holds its mean squared error (training
        only: the policy and its exports never read it).

        Raises:
            ValueError: ``output_scale`` with a length other than ``output_dim`` or a factor not above 0; an
                ``aux_group`` not in ``obs`` or empty ``aux_columns``; ``use_own_actions`` False without a
                ``"proprio"`` group of width ``PROPRIO_DIM``; ``phase_heads`` 1 or below 0; ``teacher_head`` with
                ``phase_heads`` or with state groups other than ``"proprio"``.
        """
        dist_cfg = FIXED_STD_DISTRIBUTION if dist_cfg is None else dist_cfg
        self.use_own_actions = bool(use_own_actions)  # read by _get_obs_dim, which MLPModel's __init__ calls
        super().__init__(obs, obs_groups, obs_set, output_dim, hidden_dims, activation, obs_normalization, dist_cfg)
        self.output_scale = tuple(float(f) for f in output_scale)
        if self.output_scale and (len(self.output_scale) != output_dim or min(self.output_scale) <= 0.0):
            raise ValueError(f"output_scale needs {output_dim} factors above 0, got {self.output_scale}")
        if phase_heads < 0 or phase_heads == 1:
            raise ValueError(f"phase_heads must be 0 (one output layer) or at least 2, got {phase_heads}")
        self.phase_heads = int(phase_heads)
        self.teacher_head: TeacherHead | None = None
        self.estimate: torch.Tensor | None = None
        if teacher_head:
            if self.phase_heads:
                raise ValueError("teacher_head brings the teacher's own phase heads: phase_heads must be 0")
            if self.student_groups.state_groups != ["proprio"]:
                raise ValueError(f"teacher_head reads the 'proprio' group alone, got "
                                 f"{self.student_groups.state_groups}")
            self.teacher_head = TeacherHead(teacher_head, self.mlp[-1].out_features)
            self.mlp = MLP(self._get_latent_dim(), self.teacher_head.estimate_dim, list(hidden_dims), activation)
            self.phase_heads = self.teacher_head.phases
        elif self.phase_heads:
            from dqwarp.models.teacher import PhaseHeads, TeacherModelConfig

            head = TeacherModelConfig(hidden_dims=tuple(hidden_dims), activation=activation,
                                      output_scale=self.output_scale)
            self.mlp = PhaseHeads(self._get_latent_dim(), self.mlp[-1].out_features, self.phase_heads, head)
        elif self.output_scale:
            self.mlp.append(self.scale_module())
        self.aux_group, self.aux_columns = aux_group, tuple(int(c) for c in aux_columns)
        self.aux_head = None
        self.aux_loss: torch.Tensor | None = None
        if aux_group:
            start, stop = self.aux_columns
            if aux_group not in obs.keys() or not 0 <= start < stop <= obs[aux_group].shape[-1]:
                raise ValueError(f"aux_group {aux_group!r} with columns {self.aux_columns}: not in the observations")
            self.aux_head = nn.Linear(self._get_latent_dim(), stop - start)

    def phase_forward(self, obs: TensorDict, phase: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """For the fit (``phase_heads``): the deterministic action (B, 9) of each sample's ``phase`` (B,) head
        rather than the most likely one's, and the phase logits (B, P). One step of a batch, as ``forward``
        without masks (a recurrent student's hidden state advances)."""
        from dqwarp.models.teacher import select_phase

        if not self.phase_heads:
            raise ValueError("phase_forward needs a student with phase_heads")
        latent = self.get_latent(obs)
        if self.teacher_head is not None:
            outs, logits = self.teacher_head.split(self._estimate(latent), self._raw_state(obs))
        else:
            outs, logits = self.mlp.split(latent)
        action = self._finish(latent, select_phase(outs, phase))
        return (action if self.distribution is None else self.distribution.deterministic_output(action)), logits

    def _finish(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The action after the head: the head's (a subclass may add to it)."""
        return action

    def _output(self, action: torch.Tensor, stochastic_output: bool) -> torch.Tensor:
        """The head's action through the distribution: a sample when ``stochastic_output``, else the mean."""
        if self.distribution is not None and stochastic_output:
            self.distribution.update(action)
            return self.distribution.sample()
        return action if self.distribution is None else self.distribution.deterministic_output(action)

    def _head(self, latent: torch.Tensor, obs: TensorDict) -> torch.Tensor:
        """The head's action (B, 9) from the latent (B, L): :attr:`mlp`'s, or with a teacher head the teacher's
        head on :attr:`mlp`'s estimate of the teacher's latent."""
        if self.teacher_head is None:
            return self.mlp(latent)
        return self.teacher_head(self._estimate(latent), self._raw_state(obs))

    def _estimate(self, latent: torch.Tensor) -> torch.Tensor:
        """With a teacher head: :attr:`mlp`'s estimate (B, E) of the teacher's latent, kept in :attr:`estimate`
        while training (for the fit of ``latent_weight``, :class:`dqwarp.distill.WarmupDistillation`)."""
        est = self.mlp(latent)
        self.estimate = est if torch.is_grad_enabled() else None
        return est

    @property
    def image_encoder(self) -> nn.Module:
        """The module that maps the images to their features (:meth:`encode_images`), the part a distillation may
        freeze; a subclass sets it."""
        raise NotImplementedError

    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        """Images (..., 12, H, W) -> the features the rest of the network reads from them (per subclass)."""
        raise NotImplementedError

    def image_features(self, obs: TensorDict) -> torch.Tensor:
        """The image features of a batch: its :data:`IMAGE_FEATURES` if it carries them, else
        :meth:`encode_images` of its image group."""
        if IMAGE_FEATURES in obs.keys():
            return obs[IMAGE_FEATURES]
        return self.encode_images(obs[self.student_groups.image_group])

    def _auxiliary(self, latent: torch.Tensor, obs: TensorDict, masks: torch.Tensor | None) -> None:
        """Set :attr:`aux_loss` from the latent (B, L) of one step, when training with an auxiliary target."""
        if self.aux_head is not None and masks is None and torch.is_grad_enabled():
            start, stop = self.aux_columns
            target = obs[self.aux_group][..., start:stop]
            self.aux_loss = (self.aux_head(latent) - target).square().mean()

    def scale_module(self) -> nn.Module:
        """A module multiplying by ``output_scale`` (set)."""
        from dqwarp.models.teacher import OutputScale

        return OutputScale(self.output_scale)

    def _get_obs_dim(self, obs: TensorDict, obs_groups: dict[str, list[str]], obs_set: str) -> tuple[list[str], int]:
        """Resolve the groups (sets :attr:`student_groups` and the buffer ``state_columns``, the columns of the raw
        state the model reads); the "obs dim" is the model's state width, :attr:`state_width`."""
        g = self.student_groups = resolve_student_groups(obs, obs_groups, obs_set)
        columns = list(range(g.state_dim))
        if not self.use_own_actions:
            if "proprio" not in g.state_groups or obs["proprio"].shape[-1] != PROPRIO_DIM:
                raise ValueError(f"use_own_actions=False needs a 'proprio' group of width {PROPRIO_DIM}")
            start = sum(int(obs[name].shape[-1]) for name in g.state_groups[: g.state_groups.index("proprio")])
            dropped = {start + c for c in PROPRIO_OWN_ACTIONS}
            columns = [c for c in columns if c not in dropped]
        # not saved: a function of the config, so checkpoints keep rsl-rl's keys
        self.register_buffer("state_columns", torch.tensor(columns, dtype=torch.long), persistent=False)
        return g.groups, len(columns)

    @property
    def state_width(self) -> int:
        """Width of the state the model reads: ``student_groups.state_dim`` less the dropped columns."""
        return int(self.state_columns.numel())

    def export_inputs(self, obs: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
        """The groups as the exported model (:meth:`as_jit`) takes them: the raw robot state (..., state_dim), the
        1-D groups concatenated, and the image group (..., 12, H, W)."""
        return self._raw_state(obs), obs[self.student_groups.image_group]

    def _raw_state(self, obs: TensorDict) -> torch.Tensor:
        """The raw robot state (..., state_dim): the 1-D groups concatenated."""
        return torch.cat([obs[name] for name in self.student_groups.state_groups], dim=-1)

    def _state(self, obs: TensorDict) -> torch.Tensor:
        """The normalised robot state the model reads, (..., :attr:`state_width`)."""
        return self.obs_normalizer(self._raw_state(obs).index_select(-1, self.state_columns))

    def update_normalization(self, obs: TensorDict) -> None:
        """Update the state normaliser from a batch of observations (images are not normalised)."""
        if self.obs_normalization:
            self.obs_normalizer.update(self._raw_state(obs).index_select(-1, self.state_columns))

    @property
    def export_input_names(self) -> list[str]:
        """Names of the export inputs: the state groups (joined by ``+`` if several), then the image group."""
        return ["+".join(self.student_groups.state_groups), self.student_groups.image_group]


def conv_out_hw(image_hw: tuple[int, int], kernels: tuple[int, int] = (5, 3), pool: int = 2) -> tuple[int, int]:
    """Spatial size [pixels] after conv(k0), max-pool, conv(k1), all unpadded with stride 1."""
    h, w = image_hw
    h, w = (h - kernels[0] + 1) // pool, (w - kernels[0] + 1) // pool
    return h - kernels[1] + 1, w - kernels[1] + 1


class ConvEncoder(nn.Module):
    """The students' image CNN: (B, C, H, W) -> (B, out_dim).

    Conv(in -> c0, k5), MaxPool 2, ELU, Conv(c0 -> c1, k3), ELU, flatten, Linear(-> hidden), ELU,
    Linear(hidden -> out_dim), and an ELU after it when ``final_elu``. The DSM's frame CNN (2 -> 16 -> 32, no last
    ELU) and VBC's CNN (12 -> 32 -> 64, last ELU) are both this shape.

    Args:
        image_hw: input (H, W) [pixels].
        in_channels: input channels.
        channels: the two convolutions' output channels.
        hidden_dim: width of the first fully connected layer.
        out_dim: output width.
        final_elu: an ELU after the last layer.
    """

    def __init__(
        self,
        image_hw: tuple[int, int],
        *,
        in_channels: int = MODALITIES,
        channels: tuple[int, int] = (16, 32),
        hidden_dim: int = 128,
        out_dim: int = 64,
        final_elu: bool = False,
    ):
        super().__init__()
        h, w = conv_out_hw(image_hw)
        self.flat_dim = channels[1] * h * w
        layers = [
            nn.Conv2d(in_channels, channels[0], kernel_size=5),
            nn.MaxPool2d(2),
            nn.ELU(),
            nn.Conv2d(channels[0], channels[1], kernel_size=3),
            nn.ELU(),
            nn.Flatten(),
            nn.Linear(self.flat_dim, hidden_dim),
            nn.ELU(),
            nn.Linear(hidden_dim, out_dim),
        ]
        self.net = nn.Sequential(*layers, *([nn.ELU()] if final_elu else []))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Images (B, in_channels, H, W) -> features (B, out_dim)."""
        return self.net(x)


class KeypointEncoder(nn.Module):
    """A position-pooling frame encoder, the DSM's ``frame_encoder="keypoints"`` option (not the paper's):
    (B, 2, H, W) -> (B, out_dim).

    Conv(2 -> c0, k5, same padding), MaxPool 2, ELU, Conv(c0 -> K, k3, same padding); a spatial soft-argmax per
    channel over the pooled (H/2, W/2) map gives K expected image positions (x, y) in [-1, 1] (x along the width,
    the centres of the first and last pooled cells at -1 and 1); with the mask's area (percent of the frame)
    and the mean of the masked depth channel over the mask (0 without a mask), the 2K + 2 features go through
    Linear(-> hidden), ELU, Linear(hidden -> out_dim). The paper's frame CNN flattens a 32 x 23 x 44 map into a
    fully connected layer, whose weights at each place learn only from the frames with the object there; the
    soft-argmax shares every weight over all places (on 1,920 samples it located the object better and sooner,
    ``docs/log/student.md``).

    Args:
        image_hw: input (H, W) [pixels].
        channels: the first convolution's channels.
        keypoints: K, the second convolution's channels.
        hidden_dim: width of the fully connected layer.
        out_dim: output width.
    """

    def __init__(self, image_hw: tuple[int, int], *, channels: int = 16, keypoints: int = 16, hidden_dim: int = 128,
                 out_dim: int = 64):
        super().__init__()
        h, w = image_hw[0] // 2, image_hw[1] // 2
        self.conv = nn.Sequential(
            nn.Conv2d(MODALITIES, channels, kernel_size=5, padding=2),
            nn.MaxPool2d(2),
            nn.ELU(),
            nn.Conv2d(channels, keypoints, kernel_size=3, padding=1),
        )
        ys, xs = torch.meshgrid(torch.linspace(-1.0, 1.0, h), torch.linspace(-1.0, 1.0, w), indexing="ij")
        self.register_buffer("grid", torch.stack([xs.flatten(), ys.flatten()], dim=-1), persistent=False)
        self.mlp = nn.Sequential(nn.Linear(2 * keypoints + 2, hidden_dim), nn.ELU(), nn.Linear(hidden_dim, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Frames (B, 2, H, W) (mask, masked depth) -> features (B, out_dim)."""
        weights = torch.softmax(self.conv(x).flatten(2), dim=-1)  # (B, K, H/2 * W/2)
        points = weights @ self.grid  # (B, K, 2)
        mask, depth = x[:, 0].flatten(1), x[:, 1].flatten(1)
        area = mask.sum(1)
        stats = torch.stack([100.0 * area / mask.shape[1], depth.sum(1) / area.clamp(min=1.0)], dim=-1)
        return self.mlp(torch.cat([points.flatten(1), stats], dim=-1))


def sinusoidal_encoding(max_len: int, dim: int) -> torch.Tensor:
    """The transformer's sine/cosine position table (max_len, dim): even columns sin, odd cos."""
    pos = torch.arange(max_len, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(max_len, dim)
    table[:, 0::2] = torch.sin(pos * freq)
    table[:, 1::2] = torch.cos(pos * freq)
    return table


class GuidedTransformer(nn.Module):
    """One view's stream: frame tokens guided by a prepended robot-state token.

    ``tokens = [Linear(state), frames + PE]`` (1 + T tokens), a post-norm ``nn.TransformerEncoder``, then the mean
    of the T visual output tokens.

    Args:
        state_dim: robot-state width.
        d_model: token width.
        num_heads: attention heads.
        num_layers: encoder layers.
        dim_feedforward: encoder feed-forward width (PyTorch's default 2048; the original kept it).
        dropout: encoder dropout (active in train mode only).
        max_len: rows of the position table (>= frames).
    """

    def __init__(
        self,
        state_dim: int,
        *,
        d_model: int = 64,
        num_heads: int = 2,
        num_layers: int = 2,
        dim_feedforward: int = 2048,
        dropout: float = 0.1,
        max_len: int = 10,
    ):
        super().__init__()
        self.state_token = nn.Linear(state_dim, d_model)
        self.register_buffer("position", sinusoidal_encoding(max_len, d_model), persistent=False)
        layer = nn.TransformerEncoderLayer(
            d_model, num_heads, dim_feedforward=dim_feedforward, dropout=dropout, batch_first=True
        )
        self.encoder = nn.TransformerEncoder(layer, num_layers, enable_nested_tensor=False)

    def forward(self, frames: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Frame tokens (B, T, d_model) and state (B, state_dim) -> view feature (B, d_model)."""
        t = frames.shape[1]
        tokens = torch.cat([self.state_token(state).unsqueeze(1), frames + self.position[:t]], dim=1)
        return self.encoder(tokens)[:, 1:].mean(dim=1)


class DSMEncoder(nn.Module):
    """Images and state -> the fusion vector ``[wrist stream 64, base stream 64, state]``.

    Args:
        state_dim: robot-state width.
        image_hw: (H, W) [pixels] of the image group.
        token_dim: frame token and stream width.
        cnn_channels: the frame CNN's convolution channels.
        cnn_hidden_dim: the frame CNN's first fully connected width.
        num_heads, num_layers, dim_feedforward, dropout: the transformers' (:class:`GuidedTransformer`).
        channels_last: feed the frame CNN channels-last tensors (a CPU speed option; same result up to rounding).
        frame_encoder: ``"cnn"`` (the paper's :class:`ConvEncoder`) or ``"keypoints"`` (:class:`KeypointEncoder`,
            with ``cnn_channels[0]`` channels and ``cnn_channels[1]`` keypoints).

    Raises:
        ValueError: an unknown ``frame_encoder``.
    """

    def __init__(
        self,
        state_dim: int,
        image_hw: tuple[int, int],
        *,
        token_dim: int = 64,
        cnn_channels: tuple[int, int] = (16, 32),
        cnn_hidden_dim: int = 128,
        num_heads: int = 2,
        num_layers: int = 2,
        dim_feedforward: int = 2048,
        dropout: float = 0.1,
        channels_last: bool = False,
        frame_encoder: str = "cnn",
    ):
        super().__init__()
        if frame_encoder not in FRAME_ENCODERS:
            raise ValueError(f"frame_encoder must be one of {FRAME_ENCODERS}, got {frame_encoder!r}")
        self.frames = FRAMES
        self.views = VIEWS
        self.modalities = MODALITIES
        self.channels_last = channels_last
        self.out_dim = 2 * token_dim + state_dim
        if frame_encoder == "keypoints":
            self.frame_cnn = KeypointEncoder(image_hw, channels=cnn_channels[0], keypoints=cnn_channels[1],
                                             hidden_dim=cnn_hidden_dim, out_dim=token_dim)
        else:
            self.frame_cnn = ConvEncoder(image_hw, channels=cnn_channels, hidden_dim=cnn_hidden_dim, out_dim=token_dim)
        kw = dict(
            d_model=token_dim,
            num_heads=num_heads,
            num_layers=num_layers,
            dim_feedforward=dim_feedforward,
            dropout=dropout,
        )
        self.wrist_transformer = GuidedTransformer(state_dim, **kw)
        self.base_transformer = GuidedTransformer(state_dim, **kw)
        self.wrist_proj = nn.Linear(token_dim, token_dim)
        self.base_proj = nn.Linear(token_dim, token_dim)

    def forward(self, state: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        """State (B, state_dim) and images (B, 12, H, W), dqwarp's channel order -> fusion (B, out_dim)."""
        return self.fuse(state, self.frame_tokens(images))

    def frame_tokens(self, images: torch.Tensor) -> torch.Tensor:
        """Images (B, 12, H, W), dqwarp's channel order -> frame tokens (B, views 2, frames 3, token_dim), the
        frame CNN's output (base view first)."""
        b, h, w = images.shape[0], images.shape[2], images.shape[3]
        # (B, 12, H, W) is (B, view, frame, k, H, W) in memory: one CNN pass over all B * 6 frames
        x = images.reshape(b * self.views * self.frames, self.modalities, h, w)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.frame_cnn(x).view(b, self.views, self.frames, -1)

    def fuse(self, state: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """State (B, state_dim) and frame tokens (B, 2, 3, token_dim) (:meth:`frame_tokens`) -> fusion (B, out_dim)."""
        base = self.base_transformer(tokens[:, 0], state)
        wrist = self.wrist_transformer(tokens[:, 1], state)
        return torch.cat([self.wrist_proj(wrist), self.base_proj(base), state], dim=-1)


class ResidualHead(nn.Module):
    """The original's residual MLP: ``[fusion, action] -> hidden -> ... -> action_dim`` (ELU), a correction.

    Args:
        fusion_dim: fusion width.
        action_dim: action width (9).
        hidden_dims: hidden widths.
    """

    def __init__(self, fusion_dim: int, action_dim: int, hidden_dims: tuple[int, ...] = (128, 64)):
        super().__init__()
        self.mlp = MLP(fusion_dim + action_dim, action_dim, list(hidden_dims), "elu")

    def forward(self, fusion: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Fusion (B, fusion_dim) and head action (B, action_dim) -> correction (B, action_dim)."""
        return self.mlp(torch.cat([fusion, action], dim=-1))


class TeacherHead(nn.Module):
    """The teacher's MLP head on an estimate of the teacher's latent: the DSM's ``teacher_head`` option (not the
    paper's).

    The teacher (:class:`~dqwarp.models.teacher.GFMTeacher`) acts with ``head([norm(state), enc(feature), GFM])``
    (:func:`~dqwarp.models.teacher.teacher_latent_layout`). Of its latent a student knows the normalised
    ``proprio`` columns (the state's last 67, from the teacher's normaliser); the rest, the estimated part (E,
    :attr:`estimate_dim`: the object's pose and velocity, the platform's position, the base's velocity, the
    encoded object feature and the GFM's output), comes from the student's images through its own head
    (:attr:`ImageStudentModel.mlp`). With a perfect estimate the student acts as the teacher; the estimate can be
    fitted to the teacher's latent directly (``latent_weight``) rather than only through the actions. The head
    and the normaliser's statistics are copied from the teacher (:meth:`adopt`) and frozen.

    Args:
        teacher_cfg: the teacher's actor config (:class:`~dqwarp.models.teacher.TeacherModelConfig` fields, its
            ``class_name`` ignored).
        action_dim: the head's output width (9).
    """

    def __init__(self, teacher_cfg: dict, action_dim: int):
        super().__init__()
        from dqwarp.models.teacher import TeacherModelConfig, make_head, teacher_latent_layout

        cfg = TeacherModelConfig(**{k: v for k, v in teacher_cfg.items() if k != "class_name"})
        columns, latent_dim = teacher_latent_layout(cfg)
        start = TEACHER_STATE_DIM - PROPRIO_DIM  # the state's proprio columns (docs/dqbench.md)
        known = [i for i, c in enumerate(columns) if c >= start]
        estimated = [i for i in range(latent_dim) if i not in set(known)]
        self.latent_dim, self.estimate_dim, self.phases = latent_dim, len(estimated), int(cfg.phase_heads)
        self.parts: dict[str, list[int]] = {}
        """The estimate's columns by part: :data:`STATE_PARTS`, ``object_feature`` (the encoded feature), ``gfm``."""
        for k, pos in enumerate(estimated):
            if pos < len(columns):
                name = next(n for n, (a, b) in STATE_PARTS.items() if a <= columns[pos] < b)
            else:
                name = "object_feature" if pos < len(columns) + cfg.feature_dim else "gfm"
            self.parts.setdefault(name, []).append(k)
        self.register_buffer("proprio_columns", torch.tensor([columns[i] - start for i in known], dtype=torch.long))
        self.register_buffer("estimated_positions", torch.tensor(estimated, dtype=torch.long))
        # latent = cat([estimate, known]).index_select(order)
        order = torch.empty(latent_dim, dtype=torch.long)
        order[estimated] = torch.arange(len(estimated))
        order[known] = len(estimated) + torch.arange(len(known))
        self.register_buffer("order", order)
        self.register_buffer("known_mean", torch.zeros(len(known)))
        self.register_buffer("known_scale", torch.ones(len(known)))
        self.head = make_head(cfg, latent_dim, action_dim)
        self.requires_grad_(False)

    def latent(self, estimate: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """The teacher's latent (B, latent_dim) from the estimate (B, E) and the raw ``proprio`` (B, 67)."""
        known = (proprio.index_select(-1, self.proprio_columns) - self.known_mean) / self.known_scale
        return torch.cat([estimate, known], dim=-1).index_select(-1, self.order)

    def forward(self, estimate: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """The teacher head's output (B, action_dim) (its most likely phase's, with phase heads)."""
        return self.head(self.latent(estimate, proprio))

    def split(self, estimate: torch.Tensor, proprio: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """With phase heads: every phase's output (B, P, action_dim) and the phase logits (B, P)."""
        return self.head.split(self.latent(estimate, proprio))

    def target(self, teacher_latent: torch.Tensor) -> torch.Tensor:
        """The estimated part (B, E) of the teacher's latent (B, latent_dim): what the estimate is fitted to."""
        return teacher_latent.index_select(-1, self.estimated_positions)

    @torch.no_grad()
    def adopt(self, teacher: nn.Module) -> None:
        """Copy the head and the proprio columns' normaliser statistics from a loaded teacher
        (:class:`~dqwarp.models.teacher.GFMTeacher` of the same config).

        Raises:
            ValueError: a teacher whose latent is not this head's.
        """
        if teacher.input.latent_dim != self.latent_dim:
            raise ValueError(f"the teacher's latent has {teacher.input.latent_dim} columns, this head reads "
                             f"{self.latent_dim}")
        self.head.load_state_dict(teacher.mlp.state_dict())
        norm = teacher.input.state_normalizer
        positions = [int(i) for i in range(self.latent_dim) if int(self.order[i]) >= self.estimate_dim]
        if hasattr(norm, "_mean"):  # rsl-rl's EmpiricalNormalization: (x - mean) / (std + eps)
            self.known_mean.copy_(norm._mean[0, positions])
            self.known_scale.copy_(norm._std[0, positions] + norm.eps)


class ExportHead(nn.Module):
    """The export's head: ``(fusion, raw state) -> action`` (the DSM's MLP, or its teacher head on its estimate)."""

    def __init__(self, model: ImageStudentModel):
        super().__init__()
        self.mlp = copy.deepcopy(model.mlp)
        self.teacher_head = copy.deepcopy(model.teacher_head) if model.teacher_head is not None else None

    def forward(self, fusion: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        if self.teacher_head is None:
            return self.mlp(fusion)
        return self.teacher_head(self.mlp(fusion), state)


class _NoResidual(nn.Module):
    """Stands in for a disabled residual MLP in the export modules (a zero correction)."""

    def forward(self, fusion: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(action)


class DSMStudent(ImageStudentModel):
    """The DSM student as an rsl-rl model (feed-forward: the frame history is in the image group).

    Constructed by rsl-rl's ``Distillation.construct_algorithm`` as ``DSMStudent(obs, obs_groups, "student", 9,
    **cfg)``; see the module docstring for the network and the groups.

    Args:
        obs: one observation ``TensorDict`` (sizes are read from it).
        obs_groups: rsl-rl's mapping of obs sets to groups.
        obs_set: this model's set (``"student"``).
        output_dim: action width (9).
        hidden_dims: the head's hidden widths (3 layers: (128, 64)).
        activation: the head's activation.
        obs_normalization: normalise the state with rsl-rl's running ``EmpiricalNormalization`` (the original
            did not).
        distribution_cfg: rsl-rl output distribution; None gives :data:`FIXED_STD_DISTRIBUTION`.
        token_dim, cnn_channels, cnn_hidden_dim, num_heads, num_layers, dim_feedforward, dropout,
            channels_last: the encoder's (:class:`DSMEncoder`).
        residual_dims: hidden widths of the residual MLP; empty disables it.
        freeze_residual: keep the residual MLP at its initialisation (the original's state before its residual
            phase).
        output_scale: factors of the head's and the residual's outputs (:class:`ImageStudentModel`); empty: none.
        aux_group, aux_columns: the auxiliary target (:class:`ImageStudentModel`); empty: none.
        frame_encoder: the encoder's (:class:`DSMEncoder`): ``"cnn"``, the paper's, or ``"keypoints"``.
        use_own_actions: False leaves the policy's own previous outputs out of the state
            (:class:`ImageStudentModel`).
        phase_heads: one output layer per phase of the teacher (:class:`ImageStudentModel`); 0: one.
        teacher_head: the teacher's actor config: its head, frozen, on the DSM head's estimate of its latent
            (:class:`TeacherHead`; not the paper's); needs ``residual_dims`` empty. None: the paper's head.
    """

    is_recurrent: bool = False

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        hidden_dims: tuple[int, ...] | list[int] = (128, 64),
        activation: str = "elu",
        obs_normalization: bool = False,
        distribution_cfg: dict | None = None,
        *,
        token_dim: int = 64,
        cnn_channels: tuple[int, int] | list[int] = (16, 32),
        cnn_hidden_dim: int = 128,
        num_heads: int = 2,
        num_layers: int = 2,
        dim_feedforward: int = 2048,
        dropout: float = 0.1,
        channels_last: bool = False,
        residual_dims: tuple[int, ...] | list[int] = (128, 64),
        freeze_residual: bool = False,
        output_scale: tuple[float, ...] | list[float] = (),
        aux_group: str = "",
        aux_columns: tuple[int, int] | list[int] = (0, 3),
        frame_encoder: str = "cnn",
        use_own_actions: bool = True,
        phase_heads: int = 0,
        teacher_head: dict | None = None,
    ):
        self._token_dim = token_dim
        super().__init__(
            obs, obs_groups, obs_set, output_dim, hidden_dims, activation, obs_normalization, distribution_cfg,
            output_scale, aux_group, aux_columns, use_own_actions, phase_heads, teacher_head,
        )
        g = self.student_groups
        self.encoder = DSMEncoder(
            self.state_width,
            g.image_hw,
            token_dim=token_dim,
            cnn_channels=tuple(cnn_channels),
            cnn_hidden_dim=cnn_hidden_dim,
            num_heads=num_heads,
            num_layers=num_layers,
            dim_feedforward=dim_feedforward,
            dropout=dropout,
            channels_last=channels_last,
            frame_encoder=frame_encoder,
        )
        if residual_dims and teacher_head:
            raise ValueError("teacher_head replaces the head: residual_dims must be empty")
        self.residual = ResidualHead(self.encoder.out_dim, output_dim, tuple(residual_dims)) if residual_dims else None
        if self.residual is not None and self.output_scale:
            self.residual.mlp.append(self.scale_module())
        if self.residual is not None and freeze_residual:
            self.residual.requires_grad_(False)

    def _get_latent_dim(self) -> int:
        """The head's input: the fusion vector, 2 * token_dim + :attr:`state_width`."""
        return 2 * self._token_dim + self.state_width

    @property
    def image_encoder(self) -> nn.Module:
        """The frame encoder (the CNN shared over frames and views)."""
        return self.encoder.frame_cnn

    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        """Images (B, 12, H, W) -> frame tokens (B, 2, 3, token_dim) (:meth:`DSMEncoder.frame_tokens`)."""
        return self.encoder.frame_tokens(images)

    def get_latent(self, obs: TensorDict, masks: torch.Tensor | None = None, hidden_state=None) -> torch.Tensor:
        """Observations -> fusion (B, 2 * token_dim + state_dim) (and the auxiliary loss, when training one)."""
        fusion = self.encoder.fuse(self._state(obs), self.image_features(obs))
        self._auxiliary(fusion, obs, masks)
        return fusion

    def forward(
        self,
        obs: TensorDict,
        masks: torch.Tensor | None = None,
        hidden_state=None,
        stochastic_output: bool = False,
    ) -> torch.Tensor:
        """Observations -> action (B, 9): the head's action plus the residual correction, then the distribution
        (a sample when ``stochastic_output``, else the mean). Padded (T, B, ...) batches with ``masks`` are
        unpadded first, as rsl-rl's feed-forward models do."""
        if masks is not None:
            obs = unpad_trajectories(obs, masks)
        fusion = self.get_latent(obs)
        return self._output(self._finish(fusion, self._head(fusion, obs)), stochastic_output)

    def _finish(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The head's action plus the residual correction."""
        return action if self.residual is None else action + self.residual(latent, action)

    def as_jit(self) -> nn.Module:
        """A TorchScript-able copy: ``forward(state (B, S), images (B, 12, H, W)) -> action (B, 9)``."""
        return _DSMExport(self)

    def as_onnx(self, verbose: bool = False) -> nn.Module:
        """An ONNX-exportable copy with ``get_dummy_inputs``, ``input_names`` (the groups), ``output_names``."""
        return _DSMExport(self)


class _DSMExport(nn.Module):
    """Deterministic DSM on explicit tensors, for TorchScript and ONNX (CPU copies of the model's modules)."""

    is_recurrent: bool = False
    __jit_unused_properties__ = ["input_names", "output_names"]

    def __init__(self, model: DSMStudent):
        super().__init__()
        self.obs_normalizer = copy.deepcopy(model.obs_normalizer)
        self.register_buffer("state_columns", model.state_columns.detach().cpu().clone())
        self.encoder = copy.deepcopy(model.encoder)
        self.head = ExportHead(model)
        self.residual = copy.deepcopy(model.residual) if model.residual is not None else _NoResidual()
        self.deterministic_output = (
            model.distribution.as_deterministic_output_module() if model.distribution is not None else nn.Identity()
        )
        self.state_dim = model.student_groups.state_dim
        self.image_hw = model.student_groups.image_hw
        self._input_names = model.export_input_names
        self.eval()  # rsl-rl's runner scripts the copy without eval(): no dropout in the exported policy

    def forward(self, state: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        """Raw state (B, S) and images (B, 12, H, W) -> deterministic action (B, 9)."""
        fusion = self.encoder(self.obs_normalizer(state.index_select(-1, self.state_columns)), images)
        action = self.head(fusion, state)
        action = action + self.residual(fusion, action)
        return self.deterministic_output(action)

    @torch.jit.export
    def reset(self) -> None:
        """No state to reset (feed-forward)."""

    def get_dummy_inputs(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Batch-1 zero inputs for ONNX export."""
        return torch.zeros(1, self.state_dim), torch.zeros(1, IMAGE_CHANNELS, *self.image_hw)

    @property
    def input_names(self) -> list[str]:
        return self._input_names

    @property
    def output_names(self) -> list[str]:
        return ["actions"]

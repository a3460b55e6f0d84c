"""VBC's CNN + GRU student, the baseline student, as a recurrent rsl-rl model
(``class_name`` ``"dqwarp.models.cnn_gru:CNNGRUStudent"``).

The network of VBC's student (``reference/TEACHER_STUDENT.md`` 2.11, 2.13; the "CNN-based student" of the DQ
paper's Table 2 and the VBC rows), on dqwarp's observation groups:

* **CNN** over all 12 image channels at once: Conv(12 -> 32, k5), MaxPool 2, ELU, Conv(32 -> 64, k3), ELU, flatten
  (64 x 23 x 44 = 64,768), Linear(-> 128), ELU, Linear(128 -> 64), ELU.
* **GRU** (1 layer, hidden 128) over ``[state, image feature 64]`` per step; the hidden state carries the history
  (rsl-rl's :class:`~rsl_rl.modules.RNN`, so Distillation and PPO drive it: reset at dones, truncated
  back-propagation, padded (T, B, ...) batches with masks).
* **Head**: Linear(128 -> 64), ReLU, Linear(64 -> 9) (rsl-rl's ``MLP``, :attr:`mlp`).

Parameters with dqwarp's 67-D ``proprio`` (counted by hand in ``tests/test_models_student.py``): 8,435,890 with
the 9 fixed std entries of the default distribution; with the original's 61-D state the network (without a std)
has 8,433,577, the paper's 8.43 M. The 64,768 x 128 layer alone is 8,290,432.

Channel order: dqwarp's ``"images"`` (N, 12, 54, 96) has channel ``(view * 3 + frame) * 2 + k`` (base view 0-5,
wrist 6-11; :mod:`dqwarp.render`). VBC's and DQ's stack was frame-major, ``frame * 4 + {base mask, wrist mask,
base depth, wrist depth}``. With ``vbc_channel_order`` (default) the model gathers the channels into that order
before the first convolution (:data:`VBC_CHANNELS`), so its first-layer weights index channels as the original's
do. Trained from scratch, either order gives the same function class; the gather matters for comparing or
carrying first-layer weights.

Groups, distribution and export as for :class:`dqwarp.models.dsm.DSMStudent`; the exports keep the GRU state:
TorchScript in a buffer (``reset()`` zeroes it), ONNX as explicit ``h_in`` / ``h_out``.
"""

from __future__ import annotations

import copy

import torch
from rsl_rl.modules import RNN
from tensordict import TensorDict
from torch import nn

from dqwarp.models.dsm import IMAGE_CHANNELS, ConvEncoder, ExportHead, ImageStudentModel

__all__ = ["CNNGRUStudent", "VBC_CHANNELS", "vbc_channel_index"]


def vbc_channel_index() -> list[int]:
    """For each channel of the original's frame-major stack, the dqwarp channel holding it (12 entries).

    Original channel ``frame * 4 + s``, s: 0 base mask, 1 wrist mask, 2 base depth, 3 wrist depth; dqwarp channel
    ``(view * 3 + frame) * 2 + k`` with view = s % 2, k = s // 2.
    """
    return [((s % 2) * 3 + f) * 2 + s // 2 for f in range(3) for s in range(4)]


VBC_CHANNELS = tuple(vbc_channel_index())
"""dqwarp channel of each original channel: ``images[:, VBC_CHANNELS]`` is the stack in VBC's order."""


class _ImageFeatures(nn.Module):
    """Channel gather (optional), channels-last (optional) and VBC's CNN: (B, 12, H, W) -> (B, 64)."""

    def __init__(self, cnn: ConvEncoder, vbc_channel_order: bool, channels_last: bool):
        super().__init__()
        self.cnn = cnn
        self.reorder = vbc_channel_order
        self.channels_last = channels_last
        self.register_buffer("channel_index", torch.tensor(VBC_CHANNELS, dtype=torch.long), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.index_select(1, self.channel_index) if self.reorder else images
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.cnn(x)


class CNNGRUStudent(ImageStudentModel):
    """VBC's CNN + GRU student as a recurrent rsl-rl model; see the module docstring.

    Args:
        obs: one observation ``TensorDict`` (sizes are read from it).
        obs_groups: rsl-rl's mapping of obs sets to groups.
        obs_set: this model's set (``"student"``).
        output_dim: action width (9).
        hidden_dims: the head's hidden widths ((64,)).
        activation: the head's activation (ReLU, as VBC's).
        obs_normalization: normalise the state with rsl-rl's running normaliser (VBC did not).
        distribution_cfg: rsl-rl output distribution; None gives :data:`~dqwarp.models.dsm.FIXED_STD_DISTRIBUTION`.
        rnn_type: ``"gru"`` (VBC) or ``"lstm"``.
        rnn_hidden_dim: recurrent state width.
        rnn_num_layers: recurrent layers.
        feature_dim: image feature width.
        cnn_channels: the CNN's convolution channels.
        cnn_hidden_dim: the CNN's first fully connected width.
        vbc_channel_order: gather the images into VBC's channel order first (:data:`VBC_CHANNELS`).
        channels_last: feed the CNN channels-last tensors (a CPU speed option).
        output_scale: factors of the head's outputs (:class:`~dqwarp.models.dsm.ImageStudentModel`); empty: none.
        aux_group, aux_columns: the auxiliary target on the recurrent output (the same class); empty: none.
        use_own_actions: False leaves the policy's own previous outputs out of the state (the same class).
        phase_heads: one output layer per phase of the teacher (the same class); 0: one.
        teacher_head: the teacher's actor config: its head, frozen, on the head's estimate of its latent (the same
            class; :class:`~dqwarp.models.dsm.TeacherHead`; not VBC's). None: VBC's head.
    """

    is_recurrent: bool = True

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        hidden_dims: tuple[int, ...] | list[int] = (64,),
        activation: str = "relu",
        obs_normalization: bool = False,
        distribution_cfg: dict | None = None,
        *,
        rnn_type: str = "gru",
        rnn_hidden_dim: int = 128,
        rnn_num_layers: int = 1,
        feature_dim: int = 64,
        cnn_channels: tuple[int, int] | list[int] = (32, 64),
        cnn_hidden_dim: int = 128,
        vbc_channel_order: bool = True,
        channels_last: bool = False,
        output_scale: tuple[float, ...] | list[float] = (),
        aux_group: str = "",
        aux_columns: tuple[int, int] | list[int] = (0, 3),
        use_own_actions: bool = True,
        phase_heads: int = 0,
        teacher_head: dict | None = None,
    ):
        if rnn_type not in ("gru", "lstm"):
            raise ValueError(f"rnn_type must be 'gru' or 'lstm', got {rnn_type!r}")
        self._rnn_hidden_dim = rnn_hidden_dim
        super().__init__(
            obs, obs_groups, obs_set, output_dim, hidden_dims, activation, obs_normalization, distribution_cfg,
            output_scale, aux_group, aux_columns, use_own_actions, phase_heads, teacher_head,
        )
        g = self.student_groups
        cnn = ConvEncoder(
            g.image_hw,
            in_channels=IMAGE_CHANNELS,
            channels=tuple(cnn_channels),
            hidden_dim=cnn_hidden_dim,
            out_dim=feature_dim,
            final_elu=True,
        )
        self.features = _ImageFeatures(cnn, vbc_channel_order, channels_last)
        self.rnn = RNN(self.state_width + feature_dim, rnn_hidden_dim, rnn_num_layers, rnn_type)

    def _get_latent_dim(self) -> int:
        """The head's input: the recurrent output."""
        return self._rnn_hidden_dim

    def get_latent(self, obs: TensorDict, masks: torch.Tensor | None = None, hidden_state=None) -> torch.Tensor:
        """Observations -> recurrent output.

        One step (no masks): groups (B, ...) -> (B, rnn_hidden_dim), advancing the stored hidden state. Padded
        trajectories (masks (T, B), ``hidden_state`` given): groups (T, B, ...) -> the unpadded outputs, as rsl-rl's
        :class:`~rsl_rl.modules.RNN` returns them.
        """
        state = self._state(obs)
        feats = self.image_features(obs)
        latent = self.rnn(torch.cat([state, feats], dim=-1), masks, hidden_state).squeeze(0)
        self._auxiliary(latent, obs, masks)
        return latent

    def forward(self, obs: TensorDict, masks: torch.Tensor | None = None, hidden_state=None,
                stochastic_output: bool = False) -> torch.Tensor:
        """rsl-rl's forward; with a teacher head one step at a time (no ``masks``): the teacher's head on the
        estimate (:meth:`ImageStudentModel._head`).

        Raises:
            NotImplementedError: padded trajectories (``masks``) with a teacher head.
        """
        if self.teacher_head is None:
            return super().forward(obs, masks, hidden_state, stochastic_output)
        if masks is not None:
            raise NotImplementedError("a teacher head steps one step at a time (the replay's update), not padded "
                                      "trajectories")
        return self._output(self._head(self.get_latent(obs), obs), stochastic_output)

    @property
    def image_encoder(self) -> nn.Module:
        """The CNN (with its channel gather)."""
        return self.features

    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        """Images (..., 12, H, W) -> CNN features (..., feature_dim)."""
        lead = images.shape[:-3]
        return self.features(images.reshape(-1, *images.shape[-3:])).view(*lead, -1)

    def reset(self, dones: torch.Tensor | None = None, hidden_state=None) -> None:
        """Zero the hidden state of the done envs (dones (B,)), or set / clear all of it."""
        self.rnn.reset(dones, hidden_state)

    def get_hidden_state(self):
        """The recurrent state (layers, B, rnn_hidden_dim) (a tuple for an LSTM), or None before the first step."""
        return self.rnn.hidden_state

    def detach_hidden_state(self, dones: torch.Tensor | None = None) -> None:
        """Cut the graph through the hidden state (of the done envs only, if given)."""
        self.rnn.detach_hidden_state(dones)

    def as_jit(self) -> nn.Module:
        """A TorchScript-able copy: ``forward(state (B, S), images (B, 12, H, W)) -> action (B, 9)``, the GRU state
        kept in a buffer (re-zeroed when B changes); ``reset()`` zeroes it."""
        if not isinstance(self.rnn.rnn, nn.GRU):
            raise NotImplementedError("export is implemented for the GRU")
        return _CNNGRUJit(self)

    def as_onnx(self, verbose: bool = False) -> nn.Module:
        """An ONNX-exportable copy: ``(state, images, h_in (layers, B, H)) -> (actions, h_out)``."""
        if not isinstance(self.rnn.rnn, nn.GRU):
            raise NotImplementedError("export is implemented for the GRU")
        return _CNNGRUOnnx(self)


class _CNNGRUExportBase(nn.Module):
    """CPU copies of the student's modules for export."""

    __jit_unused_properties__ = ["input_names", "output_names"]

    def __init__(self, model: CNNGRUStudent):
        super().__init__()
        self.obs_normalizer = copy.deepcopy(model.obs_normalizer)
        self.register_buffer("state_columns", model.state_columns.detach().cpu().clone())
        self.features = copy.deepcopy(model.features)
        self.gru = copy.deepcopy(model.rnn.rnn).cpu()
        self.head = ExportHead(model)
        self.deterministic_output = (
            model.distribution.as_deterministic_output_module() if model.distribution is not None else nn.Identity()
        )
        self.state_dim = model.student_groups.state_dim
        self.image_hw = model.student_groups.image_hw
        self.num_layers = self.gru.num_layers
        self.hidden_size = self.gru.hidden_size
        self._input_names = model.export_input_names
        self.eval()

    def step(self, state: torch.Tensor, images: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step: raw state (B, S), (B, 12, H, W), hidden (layers, B, hidden) -> action (B, 9), new hidden."""
        x = torch.cat([self.obs_normalizer(state.index_select(-1, self.state_columns)), self.features(images)], dim=-1)
        y, h_out = self.gru(x.unsqueeze(0), h)
        return self.deterministic_output(self.head(y.squeeze(0), state)), h_out


class _CNNGRUJit(_CNNGRUExportBase):
    """TorchScript export: the hidden state lives in :attr:`hidden_state`."""

    is_recurrent: bool = True

    def __init__(self, model: CNNGRUStudent):
        super().__init__(model)
        self.register_buffer("hidden_state", torch.zeros(self.num_layers, 1, self.hidden_size))

    def forward(self, state: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        """State (B, S), images (B, 12, H, W) -> deterministic action (B, 9); advances the hidden state."""
        if self.hidden_state.shape[1] != state.shape[0]:
            self.hidden_state = torch.zeros(self.num_layers, state.shape[0], self.hidden_size, dtype=state.dtype)
        action, h = self.step(state, images, self.hidden_state)
        self.hidden_state = h
        return action

    @torch.jit.export
    def reset(self) -> None:
        """Zero the hidden state (an episode start)."""
        self.hidden_state = torch.zeros_like(self.hidden_state)


class _CNNGRUOnnx(_CNNGRUExportBase):
    """ONNX export: the hidden state is an input and an output."""

    is_recurrent: bool = True

    def forward(self, state: torch.Tensor, images: torch.Tensor, h_in: torch.Tensor):
        """State (B, S), images (B, 12, H, W), h_in (layers, B, hidden) -> (action (B, 9), h_out)."""
        return self.step(state, images, h_in)

    def get_dummy_inputs(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Batch-1 zero inputs for ONNX export."""
        return (
            torch.zeros(1, self.state_dim),
            torch.zeros(1, IMAGE_CHANNELS, *self.image_hw),
            torch.zeros(self.num_layers, 1, self.hidden_size),
        )

    @property
    def input_names(self) -> list[str]:
        return [*self._input_names, "h_in"]

    @property
    def output_names(self) -> list[str]:
        return ["actions", "h_out"]

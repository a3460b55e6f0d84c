"""The student stage: DAgger distillation of a trained teacher into a vision student, on rsl-rl's distillation runner.

``python -m dqwarp.train --stage student --teacher CHECKPOINT [--student dsm|cnn_gru] --preset smoke|cpu|paper``
(``dqwarp.train``) distils the teacher of ``CHECKPOINT`` (a teacher run's ``model_<it>.pt`` beside its
``config.json``) into a student that sees only ``proprio`` and the rendered ``images`` (:mod:`dqwarp.render`, in
the loop, on the CPU too), on the benchmark task the teacher trained on. rsl-rl's ``Distillation``
(``reference/TEACHER_STUDENT.md`` 3.4) labels every visited state with the teacher's mean action and fits the
student's deterministic output by MSE; :class:`WarmupDistillation` adds the original's teacher-driven warm-up: for
the first ``warmup_steps`` vectorised steps the **teacher's** action steps the worlds (the original: 4,000 of
80,000; here :data:`STUDENT_PRESETS`' ``warmup_iterations`` x ``num_steps_per_env``), afterwards the student's
(DAgger with beta 1 then 0, as the original; no mixing).

Students (:data:`STUDENT_MODELS`): ``dsm`` (:class:`~dqwarp.models.dsm.DSMStudent`, 5.37 M), ``dsm_keypoints`` (the
same with a spatial soft-argmax frame encoder, not the paper's) and ``cnn_gru`` (VBC's
:class:`~dqwarp.models.cnn_gru.CNNGRUStudent`, 8.43 M), each with a fixed tiny output std (the loss gives the std
no gradient).
"""

from __future__ import annotations

import torch
from rsl_rl.algorithms import Distillation
from tensordict import TensorDict

from dqwarp.models.dsm import IMAGE_FEATURES

__all__ = [
    "DISTILL_ALGORITHM_KEYS",
    "DISTILL_KEYS",
    "STUDENT_MODELS",
    "STUDENT_MODEL_KEYS",
    "STUDENT_OPTIONS",
    "STUDENT_PRESETS",
    "ReplayBuffer",
    "WarmupDistillation",
    "distill_overrides",
    "student_train_cfg",
]

STUDENT_MODELS = {
    "dsm": "dqwarp.models.dsm:DSMStudent",
    "dsm_keypoints": "dqwarp.models.dsm:DSMStudent",
    "cnn_gru": "dqwarp.models.cnn_gru:CNNGRUStudent",
}
"""``--student`` choices: rsl-rl ``class_name`` of each vision student."""
STUDENT_OPTIONS = {"dsm_keypoints": {"frame_encoder": "keypoints"}}
"""The model settings of a ``--student`` choice beyond its class's defaults: ``dsm_keypoints`` is the DSM with a
spatial soft-argmax frame encoder (:class:`~dqwarp.models.dsm.KeypointEncoder`; not the paper's)."""
STUDENT_PRESETS = {
    "smoke": {
        "num_envs": 2, "iterations": 2, "num_steps_per_env": 4, "save_interval": 1, "warmup_iterations": 1,
        "mix_iterations": 0,
    },
    # a gradual hand-over over the first half: 230,400 samples are 1.4 % of the paper's
    "cpu": {
        "num_envs": 32, "iterations": 300, "num_steps_per_env": 24, "save_interval": 10, "warmup_iterations": 15,
        "mix_iterations": 135,
    },
    # the paper's 200 worlds x 80,000 vectorised steps (1.6e7 samples), 4,000 of them teacher-driven
    "paper": {
        "num_envs": 200, "iterations": 3334, "num_steps_per_env": 24, "save_interval": 100, "warmup_iterations": 167,
        "mix_iterations": 0,
    },
}
"""Presets of the student stage (``warmup_iterations``: teacher-driven iterations at the start, 5 % as the
original's 4,000 of 80,000 steps; ``mix_iterations``: the iterations after it over which the teacher's share of
the worlds falls linearly to 0, :class:`WarmupDistillation`'s ``mix_steps``; the original switched at once).
Network cost of a ``cpu`` iteration (768 samples) for the DSM, from
``docs/bench_student.json`` (batch 32, one thread, channels-last, measured under a load of 5: upper bounds): 4.9 ms
of CPU per sample forward, 12.4 ms forward + backward + Adam, about 13 s per iteration besides the physics and
the rendering."""
STUDENT_ALGORITHM = {
    "class_name": "dqwarp.distill:WarmupDistillation",
    "num_learning_epochs": 1,
    "gradient_length": 6,
    "learning_rate": 1e-4,
    "max_grad_norm": 1.0,
    "loss_type": "mse",
}
"""rsl-rl ``Distillation`` settings: one pass over each rollout in time order, an optimizer step every 6 steps (4
per 24-step rollout), lr 1e-4 (the original's 5e-5 was for about 10^5 optimizer steps; a CPU run has about 10^3),
grad-norm clip 1.0, MSE over the 9 action dimensions (the original's)."""


class ReplayBuffer:
    """The aggregated DAgger data of a distillation (Ross et al. 2011): the newest rollouts' observations, the
    teacher's labels, the dones and (for a recurrent student) its hidden state before each step, in a ring of
    whole rollouts, on the storage's device. The image groups (4-D per sample) are kept in float16 (the mask is 0 or
    1, the depth [m] keeps 3 significant digits): a 12 x 54 x 96 stack is 124 KB.

    Args:
        capacity: the most rollouts held; the oldest is overwritten.
        groups: the observation groups to keep (the student's, and the group of its auxiliary target).
    """

    def __init__(self, capacity: int, groups: list[str]):
        if capacity < 1:
            raise ValueError(f"a replay buffer holds at least one rollout, got capacity {capacity}")
        self.capacity = capacity
        self.groups = list(groups)
        self.obs: dict[str, torch.Tensor] = {}
        self.labels = self.dones = self.hidden = None
        self.size = 0
        self.next = 0

    def push(self, obs: TensorDict, labels: torch.Tensor, dones: torch.Tensor, hidden: torch.Tensor | None) -> None:
        """Add one rollout: ``obs`` (T, N, ...) groups, ``labels`` (T, N, A), ``dones`` (T, N, 1), and ``hidden``
        (T, layers, N, H), the student's state before each step (None for a feed-forward student)."""
        if self.labels is None:
            c = self.capacity
            for g in self.groups:
                x = obs[g]
                dtype = torch.float16 if x.dim() >= 5 and x.is_floating_point() and g != IMAGE_FEATURES else x.dtype
                self.obs[g] = torch.zeros(c, *x.shape, dtype=dtype, device=x.device)
            self.labels = torch.zeros(c, *labels.shape, device=labels.device)
            self.dones = torch.zeros(c, *dones.shape[:2], dtype=torch.bool, device=dones.device)
            if hidden is not None:
                self.hidden = torch.zeros(c, *hidden.shape, device=hidden.device)
        i = self.next
        for g in self.groups:
            self.obs[g][i].copy_(obs[g])
        self.labels[i].copy_(labels)
        self.dones[i].copy_(dones.view(dones.shape[0], dones.shape[1]).bool())
        if self.hidden is not None:
            self.hidden[i].copy_(hidden)
        self.next = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def convert(self, group: str, key: str, fn, capacity: int) -> None:
        """Replace the group ``group`` by ``fn`` of it under ``key`` in every stored rollout (``fn``: (T, N, ...) ->
        (T, N, ...)), and hold ``capacity`` rollouts from now on (the newest kept if fewer)."""
        if capacity < 1:
            raise ValueError(f"a replay buffer holds at least one rollout, got capacity {capacity}")
        order = [(self.next - self.size + k) % self.capacity for k in range(self.size)]  # oldest first
        old = self.obs, self.labels, self.dones, self.hidden
        self.groups = [key if g == group else g for g in self.groups]
        self.capacity, self.obs, self.size, self.next = capacity, {}, 0, 0
        self.labels = self.dones = self.hidden = None
        for i in order[-capacity:]:
            obs = {g: (fn(v[i]) if g == group else v[i]) for g, v in old[0].items()}
            obs[key] = obs.pop(group)
            self.push(obs, old[1][i], old[2][i], None if old[3] is None else old[3][i])

    def sample(self, count: int, length: int, generator: torch.Generator | None = None):
        """``count`` random sequences of ``length`` consecutive steps, each from one world of one stored rollout.

        Returns:
            ``(steps, hidden)``: per step a tuple (obs TensorDict (count, ...) in float32, labels (count, A), dones
            (count,)); and the hidden state before the first step (layers, count, H), or None.
        """
        t_len, n = self.labels.shape[1], self.labels.shape[2]
        if not 1 <= length <= t_len:
            raise ValueError(f"sequence length {length} must lie in [1, {t_len}] (the rollout's steps)")
        dev = self.labels.device
        r = torch.randint(self.size, (count,), generator=generator).to(dev)
        w = torch.randint(n, (count,), generator=generator).to(dev)
        t0 = torch.randint(t_len - length + 1, (count,), generator=generator).to(dev)
        steps = []
        for k in range(length):
            t = t0 + k
            obs = TensorDict({g: v[r, t, w].float() if v.dtype == torch.float16 else v[r, t, w]
                              for g, v in self.obs.items()}, batch_size=[count])
            steps.append((obs, self.labels[r, t, w], self.dones[r, t, w]))
        # (count, layers, H): advanced indices split by a slice put the samples first
        hidden = None if self.hidden is None else self.hidden[r, t0, :, w].transpose(0, 1).contiguous()
        return steps, hidden


class WarmupDistillation(Distillation):
    """rsl-rl's ``Distillation`` with a teacher-driven warm-up: for the first ``warmup_steps`` calls of
    :meth:`act` (vectorised env steps) the returned action, which steps the worlds, is the teacher's; the stored
    transition is the same as afterwards (the student's output and the teacher's label), so the updates do not
    change. The step count is saved with the checkpoint and restored on resume.

    With ``mix_steps`` the hand-over is gradual, DAgger's mixture policy: after the warm-up each world is stepped
    by the teacher's action with a probability falling linearly from 1 to 0 over ``mix_steps`` steps
    (:attr:`teacher_share`), by the student's otherwise (the original: 0, a hard switch).

    With ``action_scale`` the loss is the teacher's DAgger loss rather than rsl-rl's plain MSE: the squared errors in
    units of each action's range, against the teacher's action as the task applies it, an output beyond a clip
    the teacher's action also exceeds counting as right (:func:`dqwarp.imitation.action_errors`, clip-aware). In
    task units a 1-cm EE step error weighs 10^-4 where a wrong gripper sign weighs 4, so rsl-rl's MSE hardly fits
    the EE position.

    With ``replay_samples`` the update is drawn from the aggregated data (:class:`ReplayBuffer`: the newest
    ``replay_samples`` samples, the rollout just collected included) rather than from the rollout alone in time
    order: ``replay_ratio`` x the rollout's samples per update, in shuffled batches of ``replay_batch_size`` samples
    (for a recurrent student ``replay_batch_size // gradient_length`` sequences of ``gradient_length`` steps, each
    started from the hidden state the student had there, the loss averaged over the steps). rsl-rl's update fits
    each rollout once, 32 worlds at one time step after another, batches of nearly the same images; DAgger (Ross
    et al. 2011) fits the aggregated set. The buffer is not saved: a resumed run refills it.

    Args:
        warmup_steps: teacher-driven vectorised steps (0: rsl-rl's pure DAgger).
        mix_steps: vectorised steps after the warm-up over which the teacher's share falls to 0.
        action_scale: the range of each action dimension (9,) (:func:`dqwarp.imitation.action_scale`); None:
            ``loss_type``'s loss on the raw actions (the original's).
        aux_weight: the weight of the student's auxiliary loss (0: none).
        replay_samples: the replay buffer's size in samples (rounded down to whole rollouts, at least one); 0:
            rsl-rl's update.
        replay_ratio: samples replayed per update, as a multiple of the rollout's.
        replay_batch_size: samples per optimizer step of the replay.
        warmup_replay_ratio: ``replay_ratio`` of the updates after the teacher-driven warm-up's rollouts (None: the
            same): more fitting on the teacher's own states, where the auxiliary target teaches the image stream
            where the object is before the student drives.
        encoder_steps: above 0 (with a replay): after this many vectorised steps the student's image encoder
            (``image_encoder``: the DSM's frame CNN, the CNN + GRU's CNN) is frozen, and the replay keeps its image
            features (:data:`~dqwarp.models.dsm.IMAGE_FEATURES`, from ``encode_images``) instead of the images: the
            stored images are encoded once, then each new rollout's. The rest of the student trains on, at a
            fraction of the cost per sample, so that the replay's ratio and size can grow (the images are 124 KB a
            sample, the DSM's tokens 1.5 KB). On resume the encoder is frozen again at the first update.
        feature_replay_samples: the replay's size in samples once the encoder is frozen (0: ``replay_samples``).
        phase_weight: above 0 (with a replay, a teacher and a student with the same ``phase_heads``): the teacher's
            phase (the argmax of its phase logits, the phase whose output it acts with) is kept with each label;
            the student's action is fitted on that phase's output layer (``phase_forward``) and its phase logits
            by cross-entropy to it, with this weight. A blend of the teacher's phase outputs fitted by one layer
            closes the gripper late and averages the EE steps where the teacher switches phase.
        latent_weight: above 0 (with a replay and a student with a ``teacher_head``,
            :class:`~dqwarp.models.dsm.TeacherHead`): the estimated part of the teacher's latent at each step is
            kept with the label, and this weight times the mean squared error of the student's estimate of it joins
            the loss. The action loss alone reaches the estimate only through the frozen head.
        *args, **kwargs: ``Distillation``'s.

    Raises:
        ValueError: a negative ``warmup_steps``, ``mix_steps``, ``aux_weight`` or ``replay_samples``, an
            ``action_scale`` not of 9 factors above 0, an ``aux_weight`` for a student without an auxiliary target,
            a ``replay_ratio`` or ``warmup_replay_ratio`` not above 0 or a ``replay_batch_size`` below 1 (or, for a
            recurrent student, below ``gradient_length``); a ``phase_weight`` below 0, or above 0 without a
            replay or without phase heads of the same count in the teacher and the student; a negative
            ``encoder_steps`` or ``feature_replay_samples``, or ``encoder_steps`` without a replay; a negative
            ``latent_weight``, or one above 0 without a replay or a teacher head.
    """

    def __init__(self, *args, warmup_steps: int = 0, mix_steps: int = 0, action_scale: list[float] | None = None,
                 aux_weight: float = 0.0, replay_samples: int = 0, replay_ratio: float = 1.0,
                 replay_batch_size: int = 64, warmup_replay_ratio: float | None = None, phase_weight: float = 0.0,
                 encoder_steps: int = 0, feature_replay_samples: int = 0, latent_weight: float = 0.0, **kwargs):
        if warmup_steps < 0 or mix_steps < 0:
            raise ValueError(f"warmup_steps and mix_steps must be >= 0, got {warmup_steps} and {mix_steps}")
        if replay_samples < 0 or not replay_ratio > 0.0 or replay_batch_size < 1:
            raise ValueError(f"replay_samples >= 0, replay_ratio above 0 and replay_batch_size >= 1, got "
                             f"{replay_samples}, {replay_ratio} and {replay_batch_size}")
        if warmup_replay_ratio is not None and not warmup_replay_ratio > 0.0:
            raise ValueError(f"warmup_replay_ratio must be above 0, got {warmup_replay_ratio}")
        if action_scale is not None and (len(action_scale) != 9 or min(action_scale) <= 0.0):
            raise ValueError(f"action_scale needs 9 factors above 0, got {action_scale}")
        if aux_weight < 0.0 or phase_weight < 0.0 or latent_weight < 0.0:
            raise ValueError(f"aux_weight, phase_weight and latent_weight must be >= 0, got {aux_weight}, "
                             f"{phase_weight} and {latent_weight}")
        if encoder_steps < 0 or feature_replay_samples < 0:
            raise ValueError(f"encoder_steps and feature_replay_samples must be >= 0, got {encoder_steps} and "
                             f"{feature_replay_samples}")
        if encoder_steps and not replay_samples:
            raise ValueError("encoder_steps needs the replay (replay_samples above 0)")
        super().__init__(*args, **kwargs)
        self.encoder_steps = encoder_steps
        self.feature_replay_samples = feature_replay_samples or replay_samples
        self.encoder_frozen = False
        self.phase_weight = phase_weight
        self.rollout_phase = None
        self.latent_weight = latent_weight
        self.rollout_target = None
        self.teacher_head = getattr(self._raw_student, "teacher_head", None)
        if latent_weight > 0.0 and (not replay_samples or self.teacher_head is None):
            raise ValueError("latent_weight needs the replay and a student with a teacher_head")
        if phase_weight > 0.0:
            phases = getattr(self._raw_student, "phase_heads", 0)
            if not replay_samples or not phases or getattr(self._raw_teacher.mlp, "phases", None) != phases:
                raise ValueError("phase_weight needs the replay and phase heads of the same count in the teacher "
                                 f"({getattr(self._raw_teacher.mlp, 'phases', 0)}) and the student ({phases})")
        self.warmup_steps = warmup_steps
        self.mix_steps = mix_steps
        self.act_steps = 0
        if action_scale is not None:
            self.loss_fn = _range_loss(torch.tensor(action_scale, dtype=torch.float32, device=self.device))
        if aux_weight > 0.0:
            if getattr(self._raw_student, "aux_head", None) is None:
                raise ValueError("aux_weight needs a student with an auxiliary target (aux_group)")
            self.loss_fn = _with_auxiliary(self.loss_fn, self._raw_student, aux_weight)
        self.replay = None
        self.recurrent = bool(getattr(self._raw_student, "is_recurrent", False))
        if replay_samples:
            if self.recurrent and replay_batch_size < self.gradient_length:
                raise ValueError(f"replay_batch_size {replay_batch_size} holds no sequence of gradient_length "
                                 f"{self.gradient_length} steps")
            rollout = self.storage.num_transitions_per_env * self.storage.num_envs
            groups = list(self._raw_student.obs_groups)
            aux = getattr(self._raw_student, "aux_group", "")
            self.replay = ReplayBuffer(max(1, replay_samples // rollout), groups + ([aux] if aux else []))
            self.replay_steps = max(1, round(replay_ratio * rollout / replay_batch_size))
            ratio = replay_ratio if warmup_replay_ratio is None else warmup_replay_ratio
            self.warmup_replay_steps = max(1, round(ratio * rollout / replay_batch_size))
            self.replay_batch_size = replay_batch_size
            self.rollout_hidden = None

    @property
    def teacher_share(self) -> float:
        """The probability that the teacher's action steps a world at the next :meth:`act`: 1 in the warm-up, then
        falling linearly over ``mix_steps`` (``1 - k / mix_steps`` at the k-th step after the warm-up), then 0."""
        k = self.act_steps - self.warmup_steps
        if k < 0:
            return 1.0
        return max(0.0, 1.0 - k / self.mix_steps) if self.mix_steps else 0.0

    @property
    def teacher_drives(self) -> bool:
        """Whether the next :meth:`act` steps every world with the teacher's action."""
        return self.teacher_share >= 1.0

    def act(self, obs: TensorDict) -> torch.Tensor:
        share = self.teacher_share
        if self.replay is not None and self.recurrent:
            self._record_hidden(obs.batch_size[0])
        student = super().act(obs)
        if self.phase_weight > 0.0 or self.latent_weight > 0.0:
            self._record_teacher(obs)
        self.act_steps += 1
        if share >= 1.0:
            return self.transition.privileged_actions
        if share <= 0.0:
            return student
        # DAgger's mixture: each world independently, the teacher's action with probability ``share``
        teacher = torch.rand(student.shape[0], 1, device=student.device) < share
        return torch.where(teacher, self.transition.privileged_actions, student)

    @torch.no_grad()
    def _record_teacher(self, obs: TensorDict) -> None:
        """Keep, for the replay's labels, the teacher's phase at this step (the argmax of its phase logits) with
        ``phase_weight``, and the estimated part of its latent with ``latent_weight``."""
        teacher = self._raw_teacher
        latent = teacher.get_latent(obs)
        steps, t = self.storage.num_transitions_per_env, self.storage.step
        if self.phase_weight > 0.0:
            phase = teacher.mlp.split(latent)[1].argmax(-1)
            if self.rollout_phase is None:
                self.rollout_phase = torch.zeros(steps, phase.shape[0], dtype=torch.long, device=self.device)
            self.rollout_phase[t].copy_(phase)
        if self.latent_weight > 0.0:
            target = self.teacher_head.target(latent)
            if self.rollout_target is None:
                self.rollout_target = torch.zeros(steps, *target.shape, device=self.device)
            self.rollout_target[t].copy_(target)

    def _record_hidden(self, n: int) -> None:
        """Keep the recurrent student's hidden state before this step (zeros before the first) for the replay."""
        h = self._raw_student.get_hidden_state()
        if isinstance(h, tuple):
            raise NotImplementedError("the replay keeps a GRU's hidden state, not an LSTM's")
        if self.rollout_hidden is None:
            layers, width = self._raw_student.rnn.rnn.num_layers, self._raw_student.rnn.rnn.hidden_size
            steps = self.storage.num_transitions_per_env
            self.rollout_hidden = torch.zeros(steps, layers, n, width, device=self.device)
        t = self.storage.step
        if h is None:
            self.rollout_hidden[t].zero_()
        else:
            self.rollout_hidden[t].copy_(h.detach())

    def update(self) -> dict[str, float]:
        """rsl-rl's update, or with a replay buffer: the rollout joins it, then ``replay_ratio`` x the rollout's
        samples are fitted from it in shuffled batches (see the class)."""
        if self.replay is None:
            return super().update()
        self.num_updates += 1
        storage = self.storage
        if self.encoder_steps and not self.encoder_frozen and self.act_steps > self.encoder_steps:
            self._freeze_encoder()
        labels = storage.privileged_actions
        actions = labels.shape[-1]  # the label's layout: the action, the latent's estimated part, the phase
        if self.latent_weight > 0.0:  # the teacher's latent's estimated part after the action
            labels = torch.cat([labels, self.rollout_target], dim=-1)
        if self.phase_weight > 0.0:  # the teacher's phase as a last label column
            labels = torch.cat([labels, self.rollout_phase.unsqueeze(-1).to(labels.dtype)], dim=-1)
        obs = storage.observations
        if self.encoder_frozen:
            image_group = self._raw_student.student_groups.image_group
            obs = {g: obs[g] for g in self.replay.groups if g != IMAGE_FEATURES}
            obs[IMAGE_FEATURES] = self._encode(storage.observations[image_group])
        self.replay.push(obs, labels, storage.dones, self.rollout_hidden if self.recurrent else None)
        student = self.student
        live = student.get_hidden_state()
        live = live.detach().clone() if isinstance(live, torch.Tensor) else live
        length = self.gradient_length if self.recurrent else 1
        total, count = 0.0, 0
        in_warmup = self.act_steps <= self.warmup_steps  # this rollout was the teacher's
        for _ in range(self.warmup_replay_steps if in_warmup else self.replay_steps):
            steps, hidden = self.replay.sample(self.replay_batch_size // length, length)
            if self.recurrent:
                student.reset(hidden_state=hidden)
            loss = 0.0
            for obs, label, done in steps:
                action_label = label[:, :actions]
                if self.phase_weight > 0.0:
                    phase = label[:, -1].long()
                    action, logits = self._raw_student.phase_forward(obs, phase)
                    step_loss = self.loss_fn(action, action_label) + self.phase_weight * (
                        torch.nn.functional.cross_entropy(logits, phase))
                else:
                    step_loss = self.loss_fn(student(obs), action_label)
                if self.latent_weight > 0.0:
                    estimate, self._raw_student.estimate = self._raw_student.estimate, None
                    target = label[:, actions:actions + estimate.shape[-1]]
                    step_loss = step_loss + self.latent_weight * (estimate - target).square().mean()
                loss = loss + step_loss / length
                total += float(step_loss.detach())
                count += 1
                if self.recurrent:
                    student.reset(done)
            self.optimizer.zero_grad()
            loss.backward()
            if self.max_grad_norm:
                torch.nn.utils.clip_grad_norm_(student.parameters(), self.max_grad_norm)
            self.optimizer.step()
        if self.recurrent:
            student.reset(hidden_state=live)
        student.update_normalization(storage.observations.flatten(0, 1))
        storage.clear()
        return {"behavior": total / count}

    def _freeze_encoder(self) -> None:
        """Freeze the student's image encoder and turn the replay's images into their features (``encoder_steps``)."""
        self._raw_student.image_encoder.requires_grad_(False)
        self.encoder_frozen = True
        rollout = self.storage.num_transitions_per_env * self.storage.num_envs
        self.replay.convert(self._raw_student.student_groups.image_group, IMAGE_FEATURES, self._encode,
                            max(1, self.feature_replay_samples // rollout))

    @torch.no_grad()
    def _encode(self, images: torch.Tensor, chunk: int = 256) -> torch.Tensor:
        """The frozen encoder's features (T, N, ...) of a rollout's images (T, N, 12, H, W), ``chunk`` at a time."""
        flat = images.flatten(0, 1)
        feats = torch.cat([self._raw_student.encode_images(flat[i:i + chunk].float())
                           for i in range(0, flat.shape[0], chunk)])
        return feats.view(*images.shape[:2], *feats.shape[1:])

    def save(self) -> dict:
        return {**super().save(), "act_steps": self.act_steps}

    def load(self, loaded_dict: dict, load_cfg: dict | None, strict: bool) -> bool:
        resumed = super().load(loaded_dict, load_cfg, strict)
        if "student_state_dict" in loaded_dict and (load_cfg is None or load_cfg.get("student")):
            self.act_steps = int(loaded_dict.get("act_steps", 0))
        elif self.teacher_head is not None and self.teacher_loaded:  # a fresh student: the teacher's head
            self.teacher_head.adopt(self._raw_teacher)
        return resumed


DISTILL_KEYS = {
    # key: (type, least value, whether the least value itself is allowed)
    "learning_rate": (float, 0.0, False),
    "gradient_length": (int, 1, True),
    "num_learning_epochs": (int, 1, True),
    "warmup_iterations": (int, 0, True),
    "mix_iterations": (int, 0, True),
    "aux_weight": (float, 0.0, True),
    "replay_samples": (int, 0, True),
    "replay_ratio": (float, 0.0, False),
    "replay_batch_size": (int, 1, True),
    "warmup_replay_ratio": (float, 0.0, False),
    "phase_weight": (float, 0.0, True),
    "encoder_iterations": (int, 1, True),
    "feature_replay_samples": (int, 0, True),
    "latent_weight": (float, 0.0, True),
}
"""Keys of ``--distill KEY=VALUE`` with their bounds: ``learning_rate``, ``gradient_length``,
``num_learning_epochs`` and ``aux_weight`` change the algorithm (:data:`DISTILL_ALGORITHM_KEYS`), the two
``_iterations`` the preset's hand-over. ``aux_weight`` adds the auxiliary loss: the student predicts the object's
position in the robot frame (the teacher group's first 3 columns, [m]) from its latent, with that weight on the
squared error (:class:`~dqwarp.models.dsm.ImageStudentModel`; not the paper's). ``replay_samples``,
``replay_ratio`` and ``replay_batch_size`` fit the aggregated data rather than each rollout alone, and
``warmup_replay_ratio`` replays more after the teacher-driven warm-up's rollouts (:class:`WarmupDistillation`; not
the paper's). ``phase_weight`` above 0 (with a replay and a teacher with ``phase_heads``) gives the student the
teacher's phase heads: each phase's output layer and the phase logits, the action fitted on the teacher's phase's
layer and the logits by cross-entropy to the teacher's phase with that weight (not the paper's).
``encoder_iterations`` (with a replay) freezes the student's image encoder after that many iterations and replays
its features from then on, in a replay of ``feature_replay_samples`` (default ``replay_samples``;
:class:`WarmupDistillation`'s ``encoder_steps``; not the paper's). ``latent_weight`` (with a replay and the
``teacher_head`` model key) fits the student's estimate of the teacher's latent with that weight (not the
paper's)."""
DISTILL_ALGORITHM_KEYS = tuple(k for k in DISTILL_KEYS if not k.endswith("_iterations"))
"""The :data:`DISTILL_KEYS` of the algorithm config, which a resumed run takes from its ``config.json``."""
STUDENT_MODEL_KEYS = ("obs_normalization", "use_own_actions", "teacher_head")
"""Keys of ``--distill KEY=VALUE`` that set the student model (``true`` / ``false`` or ``1`` / ``0``; a resumed run
takes them from its ``config.json``): ``obs_normalization`` normalises the student's robot state with rsl-rl's
running normaliser (off by default, as the original), ``use_own_actions=false`` leaves the student's own previous
outputs (gripper and base commands, last action) out of its state
(:class:`~dqwarp.models.dsm.ImageStudentModel`), ``teacher_head=true`` gives a DSM the teacher's head, frozen, on
its estimate of the teacher's latent (:class:`~dqwarp.models.dsm.TeacherHead`); all three not the paper's."""


def distill_overrides(items: list[str] | None) -> tuple[dict, dict, dict]:
    """``["key=value", ...]`` -> (algorithm changes, preset changes, student model changes) for
    :func:`student_train_cfg`.

    ``learning_rate``, ``replay_ratio`` and ``warmup_replay_ratio`` are numbers above 0, ``aux_weight`` and
    ``phase_weight`` ones >= 0, ``gradient_length``, ``num_learning_epochs`` and ``replay_batch_size`` whole
    numbers >= 1,
    ``warmup_iterations``, ``mix_iterations`` and ``replay_samples`` whole numbers >= 0; the
    :data:`STUDENT_MODEL_KEYS` are ``true``, ``false``, ``1`` or ``0``.

    Raises:
        ValueError: a malformed item, an unknown key or a value out of its range (the message says which).
    """
    algorithm, preset, model = {}, {}, {}
    for item in items or ():
        key, sep, raw = item.partition("=")
        if not sep or key not in (*DISTILL_KEYS, *STUDENT_MODEL_KEYS):
            raise ValueError(
                f"--distill {item!r}: expected key=value with key one of {[*DISTILL_KEYS, *STUDENT_MODEL_KEYS]}"
            )
        if key in STUDENT_MODEL_KEYS:
            flag = {"true": True, "1": True, "false": False, "0": False}.get(raw.strip().lower())
            if flag is None:
                raise ValueError(f"--distill {item!r}: {key} is true or false (1 or 0)")
            model[key] = flag
            continue
        try:
            val = float(raw)
        except ValueError:
            raise ValueError(f"--distill {item!r}: {raw!r} is not a number") from None
        kind, low, low_ok = DISTILL_KEYS[key]
        if not (val >= low if low_ok else val > low) or val == float("inf") or (kind is int and val != int(val)):
            what = "a whole number" if kind is int else "a number"
            raise ValueError(f"--distill {item!r}: {key} is {what} {'>=' if low_ok else 'above'} {low}")
        (algorithm if key in DISTILL_ALGORITHM_KEYS else preset)[key] = kind(val)
    return algorithm, preset, model


def _with_auxiliary(loss_fn, student, weight: float):
    """``loss_fn`` plus ``weight`` times the auxiliary loss the student's forward of the same batch left in
    ``student.aux_loss`` (consumed, so that a stale one is never added twice)."""

    def loss(pred: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
        aux, student.aux_loss = student.aux_loss, None
        if aux is None:
            raise RuntimeError("the student's forward set no auxiliary loss (aux_group) for this batch")
        return loss_fn(pred, label) + weight * aux

    return loss


def _range_loss(scale: torch.Tensor):
    """The loss ``(student actions, teacher actions) -> scalar`` of :class:`WarmupDistillation` with
    ``action_scale``: the mean of the squared clip-aware errors in units of ``scale`` (9,)."""
    from dqwarp.imitation import action_errors

    def loss(pred: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
        return action_errors(pred.reshape(-1, 9), label.reshape(-1, 9), scale, clip_aware=True).square().mean()

    return loss


def student_train_cfg(student: str, teacher_train: dict, preset: dict, algorithm: dict | None = None,
                      action_scale: list[float] | None = None, model: dict | None = None) -> dict:
    """The ``DistillationRunner`` config of a student distilled from a teacher run.

    Args:
        student: a key of :data:`STUDENT_MODELS`.
        teacher_train: the teacher run's runner config (its ``config.json`` ``"train"``): the ``teacher`` model is
            an exact copy of its PPO ``actor`` (rsl-rl loads the teacher from ``actor_state_dict`` strictly), on the
            actor's observation groups.
        preset: a :data:`STUDENT_PRESETS` entry (or one with ``--num-envs`` / ``--iterations`` applied).
        algorithm: changes to :data:`STUDENT_ALGORITHM`.
        action_scale: the task's action ranges (9,): the student's ``output_scale`` and the loss in those units
            (:class:`WarmupDistillation`); None: raw outputs and rsl-rl's MSE on the raw actions.
        model: changes to the student model's settings (:data:`STUDENT_MODEL_KEYS`).

    Raises:
        ValueError: for an unknown student, a ``gradient_length`` that does not divide the rollout, a frozen image
            encoder (``encoder_steps``) without a replay, or a ``phase_weight`` without a replay or for a teacher
            without ``phase_heads``.
    """
    if student not in STUDENT_MODELS:
        raise ValueError(f"unknown student {student!r}; valid: {', '.join(STUDENT_MODELS)}")
    model = dict(model or {})
    if model.pop("teacher_head", False):  # the teacher's actor config, its head frozen on the DSM's estimate
        dsm = STUDENT_MODELS[student].endswith(":DSMStudent")
        model.update(teacher_head=dict(teacher_train["actor"]), **({"residual_dims": []} if dsm else {}))
    if (algorithm or {}).get("latent_weight") and ("teacher_head" not in model or not algorithm.get("replay_samples")):
        raise ValueError("latent_weight needs the teacher_head model key (teacher_head=true) and the replay "
                         "(replay_samples above 0)")
    phases = {}
    if (algorithm or {}).get("phase_weight"):
        if not teacher_train["actor"].get("phase_heads"):
            raise ValueError("phase_weight needs a teacher with phase_heads")
        if not algorithm.get("replay_samples"):
            raise ValueError("phase_weight needs the replay (replay_samples above 0)")
        if "teacher_head" not in model:  # a teacher head has the teacher's
            phases = {"phase_heads": int(teacher_train["actor"]["phase_heads"])}
    steps = preset["num_steps_per_env"]
    encoder_steps = (algorithm or {}).get("encoder_steps", preset.get("encoder_iterations", 0) * steps)
    if encoder_steps and not (algorithm or {}).get("replay_samples"):
        raise ValueError("a frozen image encoder (encoder_iterations, --image-encoder) needs the replay "
                         "(replay_samples above 0), which keeps its features")
    if algorithm and "gradient_length" in algorithm and steps % algorithm["gradient_length"]:
        raise ValueError(f"gradient_length {algorithm['gradient_length']} does not divide the rollout's {steps} steps")
    return {
        "num_steps_per_env": steps,
        "save_interval": preset["save_interval"],
        "logger": "tensorboard",
        "obs_groups": {"student": ["proprio", "images"], "teacher": list(teacher_train["obs_groups"]["actor"])},
        # channels-last convolutions: 1.4-2x less CPU per sample at batch 32 (docs/bench_student.json)
        "student": {
            "class_name": STUDENT_MODELS[student],
            "channels_last": True,
            **STUDENT_OPTIONS.get(student, {}),
            **({"output_scale": list(action_scale)} if action_scale is not None else {}),
            # the object's position in the robot frame, the teacher group's first columns (docs/dqbench.md)
            **({"aux_group": "teacher", "aux_columns": [0, 3]} if (algorithm or {}).get("aux_weight") else {}),
            **model,
            **phases,
        },
        "teacher": dict(teacher_train["actor"]),
        "algorithm": {
            **STUDENT_ALGORITHM,
            # the largest divisor of the rollout not above the default: every stored step reaches an optimizer step
            "gradient_length": max(
                d for d in range(1, STUDENT_ALGORITHM["gradient_length"] + 1) if preset["num_steps_per_env"] % d == 0
            ),
            "warmup_steps": preset["warmup_iterations"] * preset["num_steps_per_env"],
            "mix_steps": preset.get("mix_iterations", 0) * preset["num_steps_per_env"],
            "encoder_steps": encoder_steps,
            **({"action_scale": list(action_scale)} if action_scale is not None else {}),
            **(algorithm or {}),
        },
    }

"""The student stage's replay of the aggregated DAgger data (dqwarp.distill.ReplayBuffer, WarmupDistillation with
replay_samples): what is kept and drawn, the recurrent student's stored hidden states, and updates that fit."""

import pytest
import torch
from rsl_rl.models import MLPModel
from rsl_rl.storage import RolloutStorage
from tensordict import TensorDict

from dqwarp.distill import ReplayBuffer, WarmupDistillation
from dqwarp.models.cnn_gru import CNNGRUStudent
from dqwarp.models.dsm import IMAGE_FEATURES, DSMStudent

T, N, H, W = 6, 4, 20, 32
GROUPS = {"student": ["proprio", "images"], "teacher": ["teacher"]}


def _obs(n, seed):
    g = torch.Generator().manual_seed(seed)
    images = (torch.rand(n, 12, H, W, generator=g) > 0.7).float()
    images[:, 1::2] *= torch.rand(n, 6, H, W, generator=g)
    return TensorDict(
        {"proprio": torch.randn(n, 8, generator=g), "images": images, "teacher": torch.randn(n, 5, generator=g)},
        batch_size=[n],
    )


def test_replay_buffer_keeps_the_newest_rollouts_and_draws_consecutive_steps():
    buf = ReplayBuffer(2, ["proprio", "images"])
    for r in range(3):  # the first is overwritten
        t, w = torch.meshgrid(torch.arange(T), torch.arange(N), indexing="ij")
        code = (100 * r + 10 * t + w).float()  # (T, N)
        obs = TensorDict({
            "proprio": code[..., None].expand(T, N, 3).clone(),
            "images": (code[..., None, None, None] / 1000).expand(T, N, 12, 2, 2).clone(),
            "teacher": torch.zeros(T, N, 5),
        }, batch_size=[T, N])
        dones = (t == 2)[..., None].byte()
        hidden = code[:, None, :, None].expand(T, 1, N, 7).clone()
        buf.push(obs, code[..., None].expand(T, N, 9).clone(), dones, hidden)
    assert buf.size == 2 and set(buf.obs) == {"proprio", "images"} and buf.obs["images"].dtype == torch.float16
    steps, hidden = buf.sample(200, 3, torch.Generator().manual_seed(0))
    assert len(steps) == 3 and hidden.shape == (1, 200, 7)
    first = steps[0][0]["proprio"][:, 0]
    assert set((first // 100).long().tolist()) == {1, 2}  # the two newest rollouts only
    torch.testing.assert_close(hidden[0, :, 0], first)  # the state before the sequence's first step
    for k, (obs, label, done) in enumerate(steps):
        code = obs["proprio"][:, 0]
        torch.testing.assert_close(code, first + 10 * k)  # consecutive steps of one world
        torch.testing.assert_close(label[:, 0], code)
        assert obs["images"].dtype == torch.float32
        torch.testing.assert_close(obs["images"][:, 0, 0, 0], code / 1000, atol=1e-3, rtol=1e-3)  # float16
        assert torch.equal(done, (code % 100) // 10 == 2)
    with pytest.raises(ValueError, match="sequence length"):
        buf.sample(1, T + 1)
    with pytest.raises(ValueError, match="at least one rollout"):
        ReplayBuffer(0, ["proprio"])


def _algorithm(student_cls, **kw):
    torch.manual_seed(0)
    obs = _obs(N, 0)
    student = student_cls(obs, GROUPS, "student", 9)
    teacher = MLPModel(obs, GROUPS, "teacher", 9, hidden_dims=[16])
    storage = RolloutStorage("distillation", N, T, obs, [9])
    alg = WarmupDistillation(student, teacher, storage, gradient_length=3, learning_rate=1e-3, **kw)
    return alg, obs


def _rollout(alg, seed):
    for t in range(T):
        obs = _obs(N, 1000 * seed + t)
        alg.act(obs)
        dones = torch.zeros(N, dtype=torch.bool)
        dones[t % N] = t == 4
        alg.process_env_step(obs, torch.zeros(N), dones, {})


@pytest.mark.parametrize("student_cls", [DSMStudent, CNNGRUStudent])
def test_replay_update_fits_the_aggregated_data(student_cls):
    alg, _ = _algorithm(student_cls, replay_samples=3 * T * N, replay_ratio=2.0, replay_batch_size=6)
    assert alg.replay.capacity == 3 and alg.replay_steps == 2 * T * N // 6
    if alg.recurrent:
        assert alg.replay.groups == ["proprio", "images"]
    losses = []
    for it in range(12):
        _rollout(alg, it % 2)  # two rollouts seen again and again: the fit must improve on them
        before = {k: v.clone() for k, v in alg.student.state_dict().items()}
        live = alg.student.get_hidden_state()
        live = None if live is None else live.clone()
        losses.append(alg.update()["behavior"])
        assert alg.storage.step == 0  # cleared for the next rollout
        moved = [k for k, v in alg.student.state_dict().items() if not torch.equal(v, before[k])]
        assert moved
        if alg.recurrent:  # the replay leaves the rollout's hidden state as it was
            torch.testing.assert_close(alg.student.get_hidden_state(), live)
    assert alg.replay.size == 3
    assert sum(losses[-3:]) < 0.75 * sum(losses[:3])
    if alg.recurrent:
        # the hidden state recorded before each step is the one the student stepped from: zeros at the start
        alg2, _ = _algorithm(student_cls, replay_samples=T * N)
        hs = []
        for t in range(3):
            obs = _obs(N, t)
            h = alg2.student.get_hidden_state()
            hs.append(torch.zeros(1, N, 128) if h is None else h.clone())
            alg2.act(obs)
            alg2.process_env_step(obs, torch.zeros(N), torch.zeros(N, dtype=torch.bool), {})
        torch.testing.assert_close(alg2.rollout_hidden[:3], torch.stack(hs))


def test_replay_settings_are_checked():
    with pytest.raises(ValueError, match="replay_ratio"):
        _algorithm(DSMStudent, replay_samples=10, replay_ratio=0.0)
    with pytest.raises(ValueError, match="replay_samples"):
        _algorithm(DSMStudent, replay_samples=-1)
    with pytest.raises(ValueError, match="holds no sequence"):
        _algorithm(CNNGRUStudent, replay_samples=10, replay_batch_size=2)
    alg, _ = _algorithm(DSMStudent, replay_samples=1)  # less than a rollout: one rollout
    assert alg.replay.capacity == 1


def test_warmup_replay_ratio_replays_more_after_the_teachers_rollouts():
    """The updates after the warm-up's rollouts take ``warmup_replay_ratio`` x the rollout's samples, the later
    ones ``replay_ratio`` x; the warm-up's teacher actions step the worlds as before."""
    alg, _ = _algorithm(DSMStudent, replay_samples=2 * T * N, replay_ratio=1.0, replay_batch_size=8,
                        warmup_steps=2 * T, warmup_replay_ratio=3.0)
    assert (alg.replay_steps, alg.warmup_replay_steps) == (T * N // 8, 3 * T * N // 8)
    steps = []
    step = alg.optimizer.step

    def counted(*a, **k):
        steps[-1] += 1
        return step(*a, **k)

    alg.optimizer.step = counted
    for it in range(4):
        steps.append(0)
        _rollout(alg, it)
        alg.update()
    assert steps == [3 * T * N // 8] * 2 + [T * N // 8] * 2
    same, _ = _algorithm(DSMStudent, replay_samples=T * N, replay_ratio=2.0, replay_batch_size=8)
    assert same.warmup_replay_steps == same.replay_steps == 2 * T * N // 8
    with pytest.raises(ValueError, match="warmup_replay_ratio"):
        _algorithm(DSMStudent, replay_samples=10, warmup_replay_ratio=0.0)


@pytest.mark.parametrize("student_cls", [DSMStudent, CNNGRUStudent])
def test_image_features_stand_in_for_the_images(student_cls):
    """A batch that carries ``encode_images`` of its images under IMAGE_FEATURES gives the same actions, without
    the images; other features give other actions."""
    torch.manual_seed(0)
    obs = _obs(N, 0)
    student = student_cls(obs, GROUPS, "student", 9).eval()
    with torch.no_grad():
        feats = student.encode_images(obs["images"])
        ref = student(obs)
        student.reset()
        light = TensorDict({"proprio": obs["proprio"], IMAGE_FEATURES: feats}, batch_size=[N])
        torch.testing.assert_close(student(light), ref)
        student.reset()
        light[IMAGE_FEATURES] = feats + 1.0
        assert not torch.allclose(student(light), ref)
    assert feats.shape == ((N, 2, 3, 64) if student_cls is DSMStudent else (N, 64))


@pytest.mark.parametrize("student_cls", [DSMStudent, CNNGRUStudent])
def test_frozen_encoder_replays_features(student_cls):
    """With ``encoder_steps`` the image encoder trains until that step, then stays as it is while the rest trains;
    the replay's images become the frozen encoder's features (of the float16 images it held), it grows to
    ``feature_replay_samples``, and a resumed run past the step freezes at its first update."""
    alg, _ = _algorithm(student_cls, replay_samples=2 * T * N, replay_batch_size=6, encoder_steps=2 * T,
                        feature_replay_samples=4 * T * N)
    enc = alg.student.image_encoder
    kept = []
    for it in range(4):
        _rollout(alg, it)
        if it == 2:
            stored = alg.replay.obs["images"].clone()  # the two rollouts held before the freeze
            held = alg.replay.next
        before_enc = [p.clone() for p in enc.parameters()]
        before_head = [p.clone() for p in alg.student.mlp.parameters()]
        alg.update()
        enc_moved = any(not torch.equal(a, b) for a, b in zip(before_enc, enc.parameters(), strict=True))
        assert enc_moved == (it < 2) and alg.encoder_frozen == (it >= 2)
        assert any(not torch.equal(a, b) for a, b in zip(before_head, alg.student.mlp.parameters(), strict=True))
        kept.append(alg.replay.groups)
    assert "images" in kept[1] and IMAGE_FEATURES not in kept[1]
    assert IMAGE_FEATURES in kept[2] and "images" not in kept[2] and "images" not in alg.replay.obs
    assert alg.replay.capacity == 4 and alg.replay.size == 4
    assert alg.replay.obs[IMAGE_FEATURES].dtype == torch.float32
    with torch.no_grad():  # the oldest stored rollout, encoded by the frozen encoder
        oldest = stored[held % 2].flatten(0, 1).float()
        want = alg.student.encode_images(oldest).view(T, N, *alg.replay.obs[IMAGE_FEATURES].shape[3:])
    torch.testing.assert_close(alg.replay.obs[IMAGE_FEATURES][0], want)
    resumed, _ = _algorithm(student_cls, replay_samples=2 * T * N, encoder_steps=2 * T)
    resumed.act_steps = 2 * T  # as a checkpoint past the freeze restores it
    _rollout(resumed, 0)
    resumed.update()
    assert resumed.encoder_frozen and resumed.replay.capacity == 2 and IMAGE_FEATURES in resumed.replay.obs
    assert not any(p.requires_grad for p in resumed.student.image_encoder.parameters())
    with pytest.raises(ValueError, match="encoder_steps needs the replay"):
        _algorithm(student_cls, encoder_steps=T)
    with pytest.raises(ValueError, match="encoder_steps"):
        _algorithm(student_cls, replay_samples=10, encoder_steps=-1)

"""The vision students (dqwarp.models.dsm, dqwarp.models.cnn_gru): shapes, parameter counts by hand, the image
channel layout, the GRU's hidden state, export equality and a distillation update through rsl-rl."""

import json
import subprocess
import sys
import types
from pathlib import Path

import pytest
import torch
from rsl_rl.algorithms import Distillation
from rsl_rl.models import MLPModel
from rsl_rl.runners.on_policy_runner import OnPolicyRunner
from rsl_rl.utils import split_and_pad_trajectories
from tensordict import TensorDict

from dqwarp.models.cnn_gru import VBC_CHANNELS, CNNGRUStudent
from dqwarp.models.dsm import DSMStudent

H, W = 54, 96
PROPRIO = 67  # dqwarp's "proprio" group (dqwarp.kernels.dqbench.PROPRIO_DIM)
GROUPS = {"student": ["proprio", "images"], "teacher": ["teacher"]}


def _obs(n, proprio=PROPRIO, seed=0, lead=()):
    g = torch.Generator().manual_seed(seed)
    shape = (*lead, n)
    images = (torch.rand(*shape, 12, H, W, generator=g) > 0.7).float()
    images[..., 1::2, :, :] *= torch.rand(*shape, 6, H, W, generator=g)  # odd channels: mask * depth / 3 m
    return TensorDict(
        {
            "proprio": torch.randn(*shape, proprio, generator=g),
            "images": images,
            "teacher": torch.randn(*shape, 10, generator=g),
        },
        batch_size=list(shape),
    )


def _dsm(obs, **kw):
    torch.manual_seed(1)
    return DSMStudent(obs, GROUPS, "student", 9, **kw)


def _gru(obs, **kw):
    torch.manual_seed(1)
    return CNNGRUStudent(obs, GROUPS, "student", 9, **kw)


def _count(module):
    return sum(p.numel() for p in module.parameters())


def _linear(i, o):
    return i * o + o


def _conv(i, o, k):
    return i * o * k * k + o


# ---------------------------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("make", [_dsm, _gru])
def test_output_shapes_and_fixed_std(make):
    obs = _obs(3)
    model = make(obs)
    model.eval()
    with torch.no_grad():
        mean = model(obs)
        model.reset()
        sample = model(obs, stochastic_output=True)
    assert mean.shape == sample.shape == (3, 9)
    assert torch.isfinite(mean).all()
    # rsl-rl's runner logs output_std every iteration: a fixed 0.01 that gets no gradient
    torch.testing.assert_close(model.output_std, torch.full((3, 9), 0.01))
    assert not any(p.requires_grad for p in model.distribution.parameters())
    assert 0 < (sample - mean).abs().max() < 0.1


SCALE = (0.05, 0.05, 0.05, 0.1, 0.1, 0.1, 1.0, 0.45, 0.6)


@pytest.mark.parametrize("make", [_dsm, _gru])
def test_output_scale_multiplies_the_action_and_exports(make, tmp_path):
    obs = _obs(3)
    plain, scaled = make(obs), make(obs, output_scale=SCALE)
    assert _count(plain) == _count(scaled)  # a buffer, no parameters
    scaled.load_state_dict(plain.state_dict(), strict=False)  # the same weights; the scale is the new buffer
    plain.eval(), scaled.eval()
    with torch.no_grad():
        a, b = plain(obs), scaled(obs)
        if make is _dsm:  # the residual reads the head's (scaled) action: compare the head and the residual apart
            fusion = plain.get_latent(obs)
            head = plain.mlp(fusion) * torch.tensor(SCALE)
            ref = head + plain.residual.mlp(torch.cat([fusion, head], -1)) * torch.tensor(SCALE)
        else:
            ref = a * torch.tensor(SCALE)
        torch.testing.assert_close(b, ref)
    OnPolicyRunner.export_policy_to_jit(_runner(scaled), str(tmp_path))
    scaled.reset()
    with torch.no_grad():
        assert (torch.jit.load(str(tmp_path / "policy.pt"))(obs["proprio"], obs["images"]) - b).abs().max() < 1e-5
    for bad in (SCALE[:8], (*SCALE[:8], 0.0)):
        with pytest.raises(ValueError, match="output_scale"):
            make(obs, output_scale=bad)


@pytest.mark.parametrize("make", [_dsm, _gru])
def test_auxiliary_target_is_trained_apart_from_the_policy(make, tmp_path):
    obs = _obs(3)
    plain, aux = make(obs), make(obs, aux_group="teacher", aux_columns=(0, 3))
    assert _count(aux) - _count(plain) == aux.aux_head.in_features * 3 + 3
    aux.load_state_dict(plain.state_dict(), strict=False)
    plain.eval(), aux.eval()
    with torch.no_grad():
        torch.testing.assert_close(aux(obs), plain(obs))  # the policy does not read the head
        assert aux.aux_loss is None  # no loss without gradients (rollouts)
    aux.reset()
    aux.train()
    aux(obs)
    latent = aux.aux_loss
    assert latent.requires_grad and latent.item() > 0
    aux.aux_loss = None
    aux.reset()
    OnPolicyRunner.export_policy_to_jit(_runner(aux), str(tmp_path))  # the export leaves the head out
    assert not any("aux_head" in k for k in torch.jit.load(str(tmp_path / "policy.pt")).state_dict())
    with pytest.raises(ValueError, match="aux_group"):
        make(obs, aux_group="nope")
    with pytest.raises(ValueError, match="aux_group"):
        make(obs, aux_group="teacher", aux_columns=(8, 12))


@pytest.mark.parametrize("make", [_dsm, _gru])
def test_state_without_own_actions_normalised_and_exported(make, tmp_path):
    from dqwarp.models.teacher import PROPRIO_OWN_ACTIONS

    obs = _obs(3)
    model = make(obs, use_own_actions=False, obs_normalization=True)
    assert model.state_width == PROPRIO - len(PROPRIO_OWN_ACTIONS) == 55
    assert model.obs_normalizer._mean.shape[-1] == 55
    # 12 input columns fewer: the DSM's two state tokens (64 each), its head's and residual's first layers (128
    # each); the GRU's input weights (3 gates x 128)
    assert _count(make(obs)) - _count(model) == 12 * (2 * 64 + 128 + 128 if make is _dsm else 3 * 128)
    for _ in range(3):  # the running normaliser of the kept columns
        model.update_normalization(_obs(8, seed=5))
    model.eval()

    def act(o):
        model.reset()
        with torch.no_grad():
            return model(o)

    ref = act(obs)
    own = obs.clone()
    own["proprio"][:, list(PROPRIO_OWN_ACTIONS)] += 3.0  # the model's own previous outputs: not read
    torch.testing.assert_close(act(own), ref)
    kept = obs.clone()
    kept["proprio"][:, 0] += 3.0  # a kept column (the EE's x): read
    assert (act(kept) - ref).abs().max() > 1e-4
    model.reset()
    OnPolicyRunner.export_policy_to_jit(_runner(model), str(tmp_path))  # the export takes the raw 67 columns
    with torch.no_grad():
        assert (torch.jit.load(str(tmp_path / "policy.pt"))(obs["proprio"], obs["images"]) - ref).abs().max() < 1e-5
    with pytest.raises(ValueError, match="use_own_actions"):
        make(_obs(3, proprio=61), use_own_actions=False)


@pytest.mark.parametrize("make", [_dsm, _gru])
def test_phase_heads_act_with_the_most_likely_phase_and_export(make, tmp_path):
    from dqwarp.models.teacher import PhaseHeads

    obs = _obs(5)
    model = make(obs, phase_heads=3, output_scale=SCALE)
    assert isinstance(model.mlp, PhaseHeads)
    # the last layer (after 64 hidden units in both heads) has 3 x 9 outputs and 3 logits instead of 9 outputs
    assert _count(model) - _count(make(obs, output_scale=SCALE)) == (64 + 1) * (3 * 9 + 3 - 9)
    model.eval()
    with torch.no_grad():
        model.reset()
        action = model(obs)
        model.reset()
        latent = model.get_latent(obs)
        outs, logits = model.mlp.split(latent)
        assert outs.shape == (5, 3, 9) and logits.shape == (5, 3)
        for phase in range(3):  # phase_forward acts with the given phase's layer, forward with the argmax's
            model.reset()
            forced, forced_logits = model.phase_forward(obs, torch.full((5,), phase))
            torch.testing.assert_close(forced_logits, logits)
            pick = logits.argmax(-1) == phase
            torch.testing.assert_close(forced[pick], action[pick])
            if make is _gru:  # the head's output is the action: scaled per phase
                torch.testing.assert_close(forced, outs[:, phase])
    model.reset()
    OnPolicyRunner.export_policy_to_jit(_runner(model), str(tmp_path))
    with torch.no_grad():
        assert (torch.jit.load(str(tmp_path / "policy.pt"))(obs["proprio"], obs["images"]) - action).abs().max() < 1e-5
    with pytest.raises(ValueError, match="phase_heads"):
        make(obs, phase_heads=1)
    with pytest.raises(ValueError, match="phase_heads"):
        make(obs).phase_forward(obs, torch.zeros(5, dtype=torch.long))


def test_groups_are_validated():
    obs = _obs(2)
    with pytest.raises(ValueError, match="image group"):
        DSMStudent(obs, {"student": ["proprio", "teacher"]}, "student", 9)
    bad = TensorDict({"proprio": obs["proprio"], "images": obs["images"][:, :6]}, batch_size=[2])
    with pytest.raises(ValueError, match="12 channels"):
        CNNGRUStudent(bad, GROUPS, "student", 9)


# ---------------------------------------------------------------------------------------------- parameter counts


def _dsm_hand_count(state):
    cnn = _conv(2, 16, 5) + _conv(16, 32, 3) + _linear(32 * 23 * 44, 128) + _linear(128, 64)
    assert cnn == 4_158_992
    enc_layer = (
        _linear(64, 3 * 64)  # attention in-projection (q, k, v)
        + _linear(64, 64)  # attention out-projection
        + _linear(64, 2048)  # feed-forward, PyTorch's default width
        + _linear(2048, 64)
        + 2 * 2 * 64  # two LayerNorms
    )
    transformer = _linear(state, 64) + 2 * enc_layer  # state token + 2 encoder layers
    projections = 2 * _linear(64, 64)
    fusion = 64 + 64 + state
    head = _linear(fusion, 128) + _linear(128, 64) + _linear(64, 9)
    residual = _linear(fusion + 9, 128) + _linear(128, 64) + _linear(64, 9)
    std = 9
    return cnn + 2 * transformer + projections + head + residual + std


def test_dsm_parameter_count_by_hand():
    model = _dsm(_obs(2))
    assert _count(model.encoder.frame_cnn) == 4_158_992
    assert _count(model) == _dsm_hand_count(PROPRIO) == 5_369_643
    # the original's 61-D state (52 proprio + 9 last action): the paper's 5.37 M, residual MLP and std included
    paper = _dsm(_obs(2, proprio=61))
    assert _count(paper) == _dsm_hand_count(61) == 5_367_339
    assert round(_count(paper) / 1e6, 2) == 5.37
    no_residual = _dsm(_obs(2), residual_dims=())
    assert _count(model) - _count(no_residual) == _linear(195 + 9, 128) + _linear(128, 64) + _linear(64, 9)


def test_dsm_keypoints_parameter_count_by_hand():
    model = _dsm(_obs(2), frame_encoder="keypoints")
    frames = _conv(2, 16, 5) + _conv(16, 32, 3) + _linear(2 * 32 + 2, 128) + _linear(128, 64)
    assert _count(model.encoder.frame_cnn) == frames == 22_288
    assert _count(model) == _dsm_hand_count(PROPRIO) - 4_158_992 + frames
    with pytest.raises(ValueError, match="frame_encoder"):
        _dsm(_obs(2), frame_encoder="vit")


def test_keypoint_encoder_locates_the_mask():
    """With hand-set weights (the first convolution passes the mask, the second scores it), the soft-argmax is the
    mask's position in [-1, 1] and the stats are its area [%] and its mean masked depth."""
    from dqwarp.models.dsm import KeypointEncoder

    enc = KeypointEncoder((H, W), channels=2, keypoints=1)
    with torch.no_grad():
        for conv in (enc.conv[0], enc.conv[3]):
            conv.weight.zero_()
            conv.bias.zero_()
        enc.conv[0].weight[0, 0, 2, 2] = 1.0  # channel 0: the mask (ELU(1) = 1, ELU(0) = 0)
        enc.conv[3].weight[0, 0, 1, 1] = 40.0  # the keypoint's score: 40 on the (pooled) mask, 0 elsewhere
    enc.mlp = torch.nn.Identity()
    x = torch.zeros(2, 2, H, W)
    x[0, 0, 10:12, 70:72] = 1.0  # a 2 x 2 blob at rows 10-11, columns 70-71
    x[0, 1, 10:12, 70:72] = 0.5
    x[1, 0, 40, 5] = 1.0
    x[1, 1, 40, 5] = 0.25
    with torch.no_grad():
        out = enc(x)
    assert out.shape == (2, 4)
    to_unit = lambda i, n: -1.0 + 2.0 * i / (n - 1)  # noqa: E731  (pooled cell i of n)
    h, w = H // 2, W // 2  # max-pooled 2 x 2: the blob is cell (5, 35), the pixel cell (20, 2)
    expect = torch.tensor([[to_unit(35, w), to_unit(5, h), 100 * 4 / (H * W), 0.5],
                           [to_unit(2, w), to_unit(20, h), 100 / (H * W), 0.25]])
    torch.testing.assert_close(out, expect, atol=1e-4, rtol=1e-4)


def _gru_hand_count(state, std=9):
    cnn = _conv(12, 32, 5) + _conv(32, 64, 3) + _linear(64 * 23 * 44, 128) + _linear(128, 64)
    assert cnn == 8_326_816
    gru = 3 * (_linear(state + 64, 128) + _linear(128, 128))  # 3 gates, input and hidden weights with biases
    head = _linear(128, 64) + _linear(64, 9)
    return cnn + gru + head + std


def test_cnn_gru_parameter_count_by_hand():
    model = _gru(_obs(2))
    assert _count(model) == _gru_hand_count(PROPRIO) == 8_435_890
    paper = _gru(_obs(2, proprio=61))
    assert _count(paper) - 9 == _gru_hand_count(61, std=0) == 8_433_577  # the paper's 8.43 M has no std
    assert round((_count(paper) - 9) / 1e6, 2) == 8.43


# ---------------------------------------------------------------------------------------------- channel layout


def test_dsm_streams_read_their_own_view():
    obs = _obs(2)
    model = _dsm(obs)
    model.eval()
    wrist_changed = obs.clone()
    wrist_changed["images"][:, 6:12] = torch.rand(2, 6, H, W)
    with torch.no_grad():
        f0 = model.get_latent(obs)
        f1 = model.get_latent(wrist_changed)
    # fusion = [wrist stream 0:64, base stream 64:128, state]; the base view is channels 0-5 (dqwarp.render)
    torch.testing.assert_close(f1[:, 64:], f0[:, 64:])
    assert (f1[:, :64] - f0[:, :64]).abs().max() > 1e-3


@pytest.mark.parametrize("frame_encoder", ["cnn", "keypoints"])
def test_dsm_swapping_the_views_changes_the_action(frame_encoder):
    obs = _obs(2)
    model = _dsm(obs, frame_encoder=frame_encoder)
    model.eval()
    swapped = obs.clone()
    swapped["images"] = torch.cat([obs["images"][:, 6:12], obs["images"][:, 0:6]], dim=1)
    frames_reversed = obs.clone()
    frames_reversed["images"] = obs["images"].view(2, 2, 3, 2, H, W).flip(2).reshape(2, 12, H, W)
    with torch.no_grad():
        a = model(obs)
        assert (model(swapped) - a).abs().max() > 1e-4
        # the temporal encoding makes the frame order matter
        assert (model(frames_reversed) - a).abs().max() > 1e-5


def test_vbc_channel_gather():
    # dqwarp: channel (view * 3 + frame) * 2 + k; VBC / DQ: frame * 4 + [base mask, wrist mask, base depth, wrist depth]
    names = [(view, frame, k) for view in ("base", "wrist") for frame in range(3) for k in ("mask", "depth")]
    gathered = [names[c] for c in VBC_CHANNELS]
    expected = [(v, f, k) for f in range(3) for (k, v) in [("mask", "base"), ("mask", "wrist"), ("depth", "base"),
                                                              ("depth", "wrist")]]  # fmt: skip
    assert gathered == expected
    obs = _obs(2)
    model = _gru(obs)
    seen = {}
    model.features.cnn.net[0].register_forward_hook(lambda m, args, out: seen.update(x=args[0]))
    with torch.no_grad():
        model(obs)
    torch.testing.assert_close(seen["x"], obs["images"][:, list(VBC_CHANNELS)])


# ---------------------------------------------------------------------------------------------- GRU hidden state


def test_gru_hidden_state_carries_history_and_resets_on_done():
    obs = _obs(3)
    model = _gru(obs)
    model.eval()
    with torch.no_grad():
        first = model(obs)
        second = model(obs)
        h = model.get_hidden_state().clone()
        assert h.shape == (1, 3, 128)
        assert (second - first).abs().max() > 1e-5  # same input, different history
        model.reset(torch.tensor([0, 1, 0]))
        h_reset = model.get_hidden_state()
        assert (h_reset[:, 1] == 0).all()
        torch.testing.assert_close(h_reset[:, [0, 2]], h[:, [0, 2]])
        after = model(obs)
    # env 1 starts afresh: its action equals the first step's; the others continue
    torch.testing.assert_close(after[1], first[1])
    assert (after[[0, 2]] - first[[0, 2]]).abs().max() > 1e-5


def test_gru_padded_batch_equals_stepping():
    t, n = 4, 2
    obs = _obs(n, lead=(t,))
    dones = torch.zeros(t, n)
    dones[1, 0] = 1  # env 0's episode ends after step 1
    model = _gru(obs[0])
    model.eval()
    with torch.no_grad():
        stepped = []
        for i in range(t):
            stepped.append(model(obs[i]))
            model.reset(dones[i])
        stepped = torch.stack(stepped)
        padded, masks = split_and_pad_trajectories(obs, dones)
        h0 = torch.zeros(1, masks.shape[1], 128)
        batched = model(padded, masks=masks, hidden_state=h0)
    assert batched.shape == (t, n, 9)
    torch.testing.assert_close(batched, stepped, atol=1e-6, rtol=1e-5)


# ---------------------------------------------------------------------------------------------- export


def _runner(model):
    """A stand-in for rsl-rl's runner: its export methods only call ``self.alg.get_policy()``."""
    return types.SimpleNamespace(alg=types.SimpleNamespace(get_policy=lambda: model))


def _onnx_session(path):
    try:
        import onnxruntime

        sess = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        return lambda feeds: sess.run(None, feeds)
    except ImportError:
        from onnx.reference import ReferenceEvaluator

        sess = ReferenceEvaluator(str(path))
        return lambda feeds: sess.run(None, feeds)


@pytest.mark.parametrize("frame_encoder", ["cnn", "keypoints"])
def test_dsm_export_matches_module(tmp_path, frame_encoder):
    obs = _obs(4)
    model = _dsm(obs, frame_encoder=frame_encoder)
    model.train()  # as the runner leaves it after learn(): the export must still be deterministic (no dropout)
    OnPolicyRunner.export_policy_to_jit(_runner(model), str(tmp_path))
    jit = torch.jit.load(str(tmp_path / "policy.pt"))
    model.eval()
    with torch.no_grad():
        ref = model(obs)
        assert (jit(obs["proprio"], obs["images"]) - ref).abs().max() < 1e-5
    pytest.importorskip("onnx")
    OnPolicyRunner.export_policy_to_onnx(_runner(model), str(tmp_path))
    run = _onnx_session(tmp_path / "policy.onnx")
    for i in range(2):  # exported at batch 1
        out = run({"proprio": obs["proprio"][i : i + 1].numpy(), "images": obs["images"][i : i + 1].numpy()})
        assert abs(out[0] - ref[i : i + 1].numpy()).max() < 1e-5


def test_cnn_gru_export_matches_module(tmp_path):
    steps = [_obs(4, seed=s) for s in range(3)]
    model = _gru(steps[0])
    model.eval()
    OnPolicyRunner.export_policy_to_jit(_runner(model), str(tmp_path))
    jit = torch.jit.load(str(tmp_path / "policy.pt"))
    with torch.no_grad():
        refs = [model(o) for o in steps]
        for o, ref in zip(steps, refs, strict=True):
            assert (jit(o["proprio"], o["images"]) - ref).abs().max() < 1e-5
        jit.reset()
        assert (jit(steps[0]["proprio"], steps[0]["images"]) - refs[0]).abs().max() < 1e-5
    pytest.importorskip("onnx")
    OnPolicyRunner.export_policy_to_onnx(_runner(model), str(tmp_path))
    run = _onnx_session(tmp_path / "policy.onnx")
    h = torch.zeros(1, 1, 128).numpy()
    for o, ref in zip(steps, refs, strict=True):  # env 0's trajectory, exported at batch 1
        out = run({"proprio": o["proprio"][:1].numpy(), "images": o["images"][:1].numpy(), "h_in": h})
        assert abs(out[0] - ref[:1].numpy()).max() < 1e-5
        h = out[1]


# ---------------------------------------------------------------------------------------------- distillation


def _distil(alg, rollout, rounds, dones=None):
    """``rounds`` x (the rollout's steps through ``alg.act`` and ``process_env_step``, then ``alg.update()``), in
    training mode; the updates' behaviour losses. ``dones``: per step (N,), none by default."""
    n = rollout[0].batch_size[0]
    dones = dones or [torch.zeros(n)] * len(rollout)
    alg.train_mode()
    losses = []
    for _ in range(rounds):
        with torch.inference_mode():
            for obs, done in zip(rollout, dones, strict=True):
                alg.act(obs)
                alg.process_env_step(obs, torch.zeros(n), done, {})
        losses.append(alg.update()["behavior"])
    return losses


@pytest.mark.parametrize("student", ["dqwarp.models.dsm:DSMStudent", "dqwarp.models.cnn_gru:CNNGRUStudent"])
def test_distillation_update_fits_a_random_teacher(student):
    n, steps = 4, 2
    rollout = [_obs(n, seed=s) for s in range(steps)]
    dones = [torch.tensor([0, 0, 1, 0]), torch.zeros(n)]
    env = types.SimpleNamespace(num_envs=n, num_actions=9)
    cfg = {
        "num_steps_per_env": steps,
        "obs_groups": {"student": ["proprio", "images"], "teacher": ["teacher"]},
        "algorithm": {
            "class_name": "Distillation",
            "num_learning_epochs": 1,
            "gradient_length": steps,
            "learning_rate": 1e-3,
            "max_grad_norm": 1.0,
        },
        "student": {"class_name": student},
        "teacher": {"class_name": "MLPModel", "hidden_dims": [16]},
        "multi_gpu": None,
    }
    torch.manual_seed(0)
    alg = Distillation.construct_algorithm(rollout[0], env, cfg, "cpu")
    teacher_before = [p.clone() for p in alg.teacher.parameters()]
    student_before = [p.clone() for p in alg.student.parameters()]
    losses = _distil(alg, rollout, 5, dones)
    assert alg.get_policy().output_std.shape == (n, 9)  # what the runner logs
    assert all(torch.equal(a, b) for a, b in zip(teacher_before, alg.teacher.parameters(), strict=True))
    assert any(not torch.equal(a, b) for a, b in zip(student_before, alg.student.parameters(), strict=True))
    assert all(torch.isfinite(torch.tensor(losses)))
    assert losses[-1] < 0.5 * losses[0], losses


def test_warmup_distillation_fits_the_auxiliary_target():
    """With ``aux_weight`` the update also fits the student's auxiliary head to its target columns."""
    n, steps = 4, 2
    rollout = [_obs(n, seed=s) for s in range(steps)]
    env = types.SimpleNamespace(num_envs=n, num_actions=9)
    cfg = {
        "num_steps_per_env": steps,
        "obs_groups": {"student": ["proprio", "images"], "teacher": ["teacher"]},
        "algorithm": {"class_name": "dqwarp.distill:WarmupDistillation", "gradient_length": steps,
                      "learning_rate": 1e-3, "aux_weight": 1.0},
        "student": {"class_name": "dqwarp.models.dsm:DSMStudent", "aux_group": "teacher", "aux_columns": [0, 3]},
        "teacher": {"class_name": "MLPModel", "hidden_dims": [16]},
        "multi_gpu": None,
    }
    torch.manual_seed(0)
    alg = Distillation.construct_algorithm(rollout[0], env, cfg, "cpu")
    student = alg.get_policy()

    def aux_error():
        student.eval()
        with torch.no_grad():
            fusion = student.encoder(student._state(rollout[0]), rollout[0]["images"])
            return float((student.aux_head(fusion) - rollout[0]["teacher"][:, :3]).square().mean())

    before = aux_error()
    _distil(alg, rollout, 30)
    assert aux_error() < 0.5 * before
    cfg["student"] = {"class_name": "dqwarp.models.dsm:DSMStudent"}  # a weight without a target is refused
    with pytest.raises(ValueError, match="aux"):
        Distillation.construct_algorithm(rollout[0], env, cfg, "cpu")


class _PhaseTeacher(MLPModel):
    """A teacher with phase heads on an MLP latent (the committed teacher's head, on the test's groups)."""

    def __init__(self, obs, obs_groups, obs_set, output_dim, **kw):
        from dqwarp.models.teacher import PhaseHeads, TeacherModelConfig

        super().__init__(obs, obs_groups, obs_set, output_dim, hidden_dims=[16])
        self.mlp = PhaseHeads(self.obs_dim, output_dim, 3, TeacherModelConfig(hidden_dims=(16,)))

    def get_latent(self, obs, masks=None, hidden_state=None):
        return torch.cat([obs[g] for g in self.obs_groups], dim=-1) * 3.0  # distinct phases across samples


def test_warmup_distillation_fits_the_teachers_phase():
    """With ``phase_weight`` the replay keeps the teacher's phase and the student's phase logits learn it."""
    from dqwarp.models.teacher import select_phase

    n, steps = 8, 2
    rollout = [_obs(n, seed=s) for s in range(steps)]
    env = types.SimpleNamespace(num_envs=n, num_actions=9)
    algorithm = {"class_name": "dqwarp.distill:WarmupDistillation", "gradient_length": 1, "learning_rate": 1e-3,
                 "replay_samples": n * steps, "replay_batch_size": n, "replay_ratio": 2.0, "phase_weight": 1.0}
    cfg = {
        "num_steps_per_env": steps,
        "obs_groups": {"student": ["proprio", "images"], "teacher": ["teacher"]},
        "algorithm": algorithm,
        "student": {"class_name": "dqwarp.models.dsm:DSMStudent", "phase_heads": 3},
        "teacher": {"class_name": _PhaseTeacher},
        "multi_gpu": None,
    }
    torch.manual_seed(0)
    alg = Distillation.construct_algorithm(rollout[0], env, cfg, "cpu")
    student, teacher = alg.get_policy(), alg.teacher
    with torch.no_grad():
        labels = [teacher.mlp.split(teacher.get_latent(o))[1].argmax(-1) for o in rollout]
        # the teacher acts with its most likely phase's output
        outs, logits = teacher.mlp.split(teacher.get_latent(rollout[0]))
        torch.testing.assert_close(teacher(rollout[0]), select_phase(outs, logits.argmax(-1)))
    assert len(set(torch.cat(labels).tolist())) > 1

    def agreement():
        student.eval()
        with torch.no_grad():
            return float(sum((student.mlp.split(student.get_latent(o))[1].argmax(-1) == lab).float().mean()
                             for o, lab in zip(rollout, labels, strict=True)) / steps)

    before = agreement()
    _distil(alg, rollout, 20)
    assert torch.equal(alg.replay.labels[0, :, :, -1].long(), torch.stack(labels))  # the phase column
    assert agreement() == 1.0 > before
    for bad in ({"phase_weight": 1.0, "replay_samples": 0}, {"phase_weight": -1.0}):
        with pytest.raises(ValueError, match="phase_weight"):
            Distillation.construct_algorithm(rollout[0], env, {**cfg, "algorithm": {**algorithm, **bad}}, "cpu")
    cfg["student"] = {"class_name": "dqwarp.models.dsm:DSMStudent", "phase_heads": 2}  # not the teacher's count
    with pytest.raises(ValueError, match="phase_weight"):
        Distillation.construct_algorithm(rollout[0], env, cfg, "cpu")


# ---------------------------------------------------------------------------------------------- bench tool


def test_bench_student_test_mode():
    tool = Path(__file__).resolve().parents[1] / "tools" / "bench_student.py"
    out = subprocess.run(
        [sys.executable, str(tool), "--test", "--models", "cnn_gru"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    text, line = out.stdout.rsplit("}", 1)
    result = json.loads(text + "}")
    (row,) = result["rows"]
    assert row["model"] == "cnn_gru" and row["batch"] == 2 and row["parameters"] == 8_435_890
    assert 0 < row["forward_cpu_ms_per_sample"] < row["train_cpu_ms_per_sample"]
    assert line.strip().startswith("cnn_gru: train")


# ---------------------------------------------------------------------------------------------- teacher head


def _gfm_obs(n, seed=0):
    """The teacher's groups and a student's of the same worlds: ``proprio`` is the ``teacher`` group's last 67."""
    from dqwarp.models.gfm import GRASP_FEATURES

    g = torch.Generator().manual_seed(seed)
    state = torch.randn(n, 86, generator=g) * 2.0 + 1.0
    grasps = torch.randn(n, 30, GRASP_FEATURES, generator=g)
    grasps[..., 9] = (torch.rand(n, 30, generator=g) > 0.3).float()  # valid
    obs = _obs(n, seed=seed)
    obs["teacher"] = state
    obs["proprio"] = state[:, 19:].clone()
    obs["grasps"] = grasps.flatten(1)
    obs["object_feature"] = torch.rand(n, 1024, generator=g)
    return obs


@pytest.mark.parametrize("recurrent", [False, True])
def test_teacher_head_with_the_teachers_latent_is_the_teacher(tmp_path, recurrent):
    """A student's ``teacher_head``: given the estimated part of the teacher's latent, it acts exactly as the
    teacher; only its estimator trains; the export keeps the head."""
    from dqwarp.models.dsm import TeacherHead
    from dqwarp.models.teacher import GFMTeacher, make_teacher_model_cfg

    obs = _gfm_obs(16)
    cfg = make_teacher_model_cfg("actor", phase_heads=3, output_scale=list(SCALE), grasp_frame="goal",
                                 pose_repr="axes", ee_offset=True, gfm_out_dim=15)
    kwargs = {k: v for k, v in cfg.items() if k != "class_name"}
    groups = {"student": ["proprio", "images"], "teacher": ["teacher", "grasps", "object_feature"]}
    torch.manual_seed(0)
    teacher = GFMTeacher(obs, groups, "teacher", 9, **kwargs)
    teacher.update_normalization(obs)  # non-trivial statistics
    if recurrent:
        student = CNNGRUStudent(obs, groups, "student", 9, teacher_head=cfg)
    else:
        student = DSMStudent(obs, groups, "student", 9, teacher_head=cfg, residual_dims=(), frame_encoder="keypoints")
    head = student.teacher_head
    assert isinstance(head, TeacherHead) and student.phase_heads == 3
    # of the teacher's 86 + 128 + 15 latent columns the student knows the 67 normalised proprio ones
    assert (head.latent_dim, head.estimate_dim) == (229, 229 - 67)
    assert not any(p.requires_grad for p in head.parameters())
    head.adopt(teacher)
    teacher.eval()
    student.eval()
    with torch.no_grad():
        latent = teacher.get_latent(obs)
        torch.testing.assert_close(head.latent(head.target(latent), obs["proprio"]), latent)
        torch.testing.assert_close(head(head.target(latent), obs["proprio"]), teacher(obs))
        student.reset()
        action = student(obs)
        student.reset()
        torch.testing.assert_close(action, head(student.mlp(student.get_latent(obs)), obs["proprio"]))
        student.reset()
    OnPolicyRunner.export_policy_to_jit(_runner(student), str(tmp_path))
    with torch.no_grad():
        assert (torch.jit.load(str(tmp_path / "policy.pt"))(obs["proprio"], obs["images"]) - action).abs().max() < 1e-5
    if recurrent:
        with pytest.raises(NotImplementedError, match="one step"):
            student(obs, masks=torch.ones(1, 16, dtype=torch.bool))
        return
    with pytest.raises(ValueError, match="phase_heads"):
        DSMStudent(obs, groups, "student", 9, teacher_head=cfg, residual_dims=(), phase_heads=3)
    with pytest.raises(ValueError, match="residual"):
        DSMStudent(obs, groups, "student", 9, teacher_head=cfg)
    teacher.input.state_normalizer = torch.nn.Identity()
    teacher.input.latent_dim = 200
    with pytest.raises(ValueError, match="latent"):
        head.adopt(teacher)


def test_warmup_distillation_fits_the_teachers_latent():
    """With ``teacher_head`` and ``latent_weight``: a fresh student takes the loaded teacher's head, the replay
    keeps the estimated part of the teacher's latent after the action, and the student's estimate learns it."""
    from dqwarp.models.teacher import make_teacher_model_cfg

    n, steps = 8, 2
    rollout = [_gfm_obs(n, seed=s) for s in range(steps)]
    env = types.SimpleNamespace(num_envs=n, num_actions=9)
    actor = make_teacher_model_cfg("actor", phase_heads=3, output_scale=list(SCALE))
    algorithm = {"class_name": "dqwarp.distill:WarmupDistillation", "gradient_length": 1, "learning_rate": 1e-3,
                 "replay_samples": n * steps, "replay_batch_size": n, "replay_ratio": 2.0, "phase_weight": 0.5,
                 "latent_weight": 1.0, "action_scale": list(SCALE)}
    cfg = {
        "num_steps_per_env": steps,
        "obs_groups": {"student": ["proprio", "images"], "teacher": ["teacher", "grasps", "object_feature"]},
        "algorithm": algorithm,
        "student": {"class_name": "dqwarp.models.dsm:DSMStudent", "teacher_head": actor, "residual_dims": [],
                    "frame_encoder": "keypoints"},
        "teacher": actor,
        "multi_gpu": None,
    }
    torch.manual_seed(0)
    alg = Distillation.construct_algorithm(rollout[0], env, cfg, "cpu")
    student, teacher = alg.get_policy(), alg.teacher
    teacher.update_normalization(rollout[0])
    alg.load({"actor_state_dict": teacher.state_dict()}, None, True)  # as the stage loads its teacher
    head = student.teacher_head
    with torch.no_grad():
        targets = [head.target(teacher.get_latent(o)) for o in rollout]
        torch.testing.assert_close(head(targets[0], rollout[0]["proprio"]), teacher(rollout[0]))
    frozen = [p.clone() for p in head.parameters()]

    def estimate_error():
        student.eval()
        with torch.no_grad():
            return float(sum((student.mlp(student.get_latent(o)) - t).square().mean()
                             for o, t in zip(rollout, targets, strict=True)))

    before = estimate_error()
    _distil(alg, rollout, 20)
    labels = alg.replay.labels[0]  # (steps, n, 9 + E + 1)
    assert labels.shape[-1] == 9 + head.estimate_dim + 1
    torch.testing.assert_close(labels[:, :, 9:-1], torch.stack(targets))
    assert estimate_error() < 0.5 * before
    assert all(torch.equal(a, b) for a, b in zip(frozen, head.parameters(), strict=True))
    cfg["student"] = {"class_name": "dqwarp.models.dsm:DSMStudent", "phase_heads": 3}  # no head to estimate for
    with pytest.raises(ValueError, match="latent_weight"):
        Distillation.construct_algorithm(rollout[0], env, cfg, "cpu")

"""The perception warm-up (``dqwarp.encoder_pretrain``): what the fit reads of each student's encoder, that the fit
learns a position from the mask, and a collection, a fit and a distillation from the fitted encoder through the
real runner (the encoder loaded and frozen from the first update)."""

import json

import pytest
import torch
from tensordict import TensorDict

from dqwarp import encoder_pretrain, train
from dqwarp.distill import STUDENT_MODELS, STUDENT_OPTIONS


def _student(kind: str, hw=(54, 96)):
    from rsl_rl.utils import resolve_callable

    obs = TensorDict({"proprio": torch.zeros(1, 67), "images": torch.zeros(1, 12, *hw)}, batch_size=[1])
    return resolve_callable(STUDENT_MODELS[kind])(obs, {"student": ["proprio", "images"]}, "student", 9,
                                                  **STUDENT_OPTIONS.get(kind, {}))


def test_the_fit_reads_the_dsm_newest_frames_and_the_cnn_gru_stack():
    torch.manual_seed(0)
    images = (torch.rand(3, 12, 54, 96) > 0.7).float()
    for kind in ("dsm_keypoints", "dsm"):
        model = _student(kind)
        tokens = model.encode_images(images)  # (B, views, frames, token)
        features = encoder_pretrain.image_encoder_features(model, images)
        torch.testing.assert_close(features, tokens[:, :, -1].flatten(1))
        older = images.clone()
        older[:, [0, 1, 6, 7]] = 0.0  # the oldest frame of each view
        torch.testing.assert_close(encoder_pretrain.image_encoder_features(model, older), features)
        newer = images.clone()
        newer[:, [4, 5]] = 0.0  # the newest base frame
        assert not torch.allclose(encoder_pretrain.image_encoder_features(model, newer), features)
    shown = encoder_pretrain.in_view(images)
    assert shown.all() and encoder_pretrain.in_view(newer).all()  # the wrist frame still shows it
    hidden = images.clone()
    hidden[:, [4, 5, 10, 11]] = 0.0  # only older frames show it
    assert not encoder_pretrain.in_view(hidden).any()
    model = _student("cnn_gru")
    torch.testing.assert_close(encoder_pretrain.image_encoder_features(model, images),
                               model.encode_images(images).flatten(1))


def _blobs(n: int, generator: torch.Generator, hw=(18, 30)) -> dict:
    """Images whose newest frames show a 3 x 3 mask at a place given by the target's x and y, its masked depth the
    target's z; older frames empty."""
    target = torch.rand(n, 3, generator=generator) * torch.tensor([0.8, 0.6, 1.0]) + torch.tensor([0.3, -0.3, 0.2])
    images = torch.zeros(n, 12, *hw)
    rows = ((target[:, 1] + 0.3) / 0.6 * (hw[0] - 3)).long()
    cols = ((target[:, 0] - 0.3) / 0.8 * (hw[1] - 3)).long()
    for i in range(n):
        for view in (0, 1):
            c = (view * 3 + 2) * 2
            images[i, c, rows[i]:rows[i] + 3, cols[i]:cols[i] + 3] = 1.0
            images[i, c + 1, rows[i]:rows[i] + 3, cols[i]:cols[i] + 3] = target[i, 2]
    # a latent target of two parts: an affine map of the place, and a constant no image tells
    latent = torch.cat([target @ torch.tensor([[2.0, 0.0, 1.0], [0.0, -3.0, 0.0], [0.0, 0.0, 0.5]]),
                        torch.full((n, 2), 0.7)], dim=-1)
    return {"images": images.half(), "proprio": torch.randn(n, 67, generator=generator), "target": target,
            "latent_target": latent, "latent_parts": {"place": [0, 1, 2], "constant": [3, 4]}}


def test_the_fit_learns_the_place_of_the_mask(tmp_path):
    g = torch.Generator().manual_seed(0)
    torch.save(_blobs(512, g), tmp_path / "train.pt")
    torch.save(_blobs(128, g), tmp_path / "val.pt")
    out = tmp_path / "enc.pt"
    record = encoder_pretrain.fit("dsm_keypoints", [tmp_path / "train.pt"], [tmp_path / "val.pt"], out, steps=300,
                                  batch_size=32, learning_rate=3e-3, eval_every=100, progress=False)
    assert record["best_val_mean_m"] < 0.5 * record["val_mean_predictor_m"]
    assert [h["step"] for h in record["history"]] == [100, 200, 300]
    assert json.loads(out.with_suffix(".json").read_text())["best_val_mean_m"] == record["best_val_mean_m"]
    state = encoder_pretrain.load_image_encoder(out, "dsm_keypoints")
    assert set(state) == set(_student("dsm_keypoints", (18, 30)).image_encoder.state_dict())
    with pytest.raises(ValueError, match="not of 'dsm'"):
        encoder_pretrain.load_image_encoder(out, "dsm")
    torch.save(_blobs(4, g, hw=(20, 30)), tmp_path / "other.pt")
    with pytest.raises(ValueError, match="images of"):
        encoder_pretrain.fit("dsm", [tmp_path / "train.pt"], [tmp_path / "other.pt"], tmp_path / "x.pt", steps=1,
                             progress=False)
    with pytest.raises(ValueError, match="not a collection"):
        encoder_pretrain.fit("dsm", [out], [tmp_path / "val.pt"], tmp_path / "x.pt", steps=1, progress=False)
    latent = encoder_pretrain.fit("dsm_keypoints", [tmp_path / "train.pt"], [tmp_path / "val.pt"],
                                  tmp_path / "latent.pt", steps=300, batch_size=32, learning_rate=3e-3,
                                  eval_every=300, target="latent", init=out, progress=False)
    assert latent["init"] == str(out)
    assert latent["target"] == "latent" and latent["best_val_rmse"] < 0.5 * latent["val_spread"]
    parts = latent["history"][-1]["val_parts_rmse_spread"]  # per part: rmse, spread
    assert parts["constant"][1] == 0.0 and parts["place"][0] < 0.5 * parts["place"][1]
    with pytest.raises(ValueError, match="target"):
        encoder_pretrain.fit("dsm", [tmp_path / "train.pt"], [tmp_path / "val.pt"], tmp_path / "x.pt", steps=1,
                             target="shape", progress=False)


def test_collect_fit_and_distil_from_the_fitted_encoder(tmp_path, capsys):
    from dqwarp.b1z1_constants import REPO_DIR

    teacher = REPO_DIR.joinpath(*train.COMMITTED_TEACHER)
    data = tmp_path / "data"
    cli = ["--no-progress"]
    assert encoder_pretrain.main(["collect", "--teacher", str(teacher), "--seeds", "3", "--steps", "2",
                                  "--num-envs", "2", "--out", str(data), *cli]) == 0
    sample = torch.load(data / "seed3.pt", weights_only=False)
    assert sample["images"].shape == (4, 12, 54, 96) and sample["images"].dtype == torch.float16
    assert sample["proprio"].shape == (4, 67) and sample["target"].shape == (4, 3)
    # the committed teacher's latent less the 67 proprio columns a student has
    assert sample["latent_target"].shape == (4, 86 + 128 + 15 - 67)
    assert sorted(sum(sample["latent_parts"].values(), [])) == list(range(86 + 128 + 15 - 67))
    enc = tmp_path / "enc.pt"
    assert encoder_pretrain.main(["fit", "--student", "dsm", "--data", str(data / "seed3.pt"), "--val",
                                  str(data / "seed3.pt"), "--steps", "2", "--batch-size", "2", "--out", str(enc),
                                  *cli]) == 0
    fitted = encoder_pretrain.load_image_encoder(enc, "dsm")
    run = tmp_path / "student"
    cmd = ["--stage", "student", "--teacher", str(teacher), "--preset", "smoke", "--run-dir", str(run),
           "--no-progress"]
    for bad in (["--student", "cnn_gru"], []):  # another student's encoder; no replay to keep the features
        with pytest.raises(SystemExit) as e:
            train.main([*cmd, "--image-encoder", str(enc), *bad] + (["--distill", "replay_samples=16"] if bad else []))
        assert e.value.code == 2
    assert train.main([*cmd, "--image-encoder", str(enc), "--distill", "replay_samples=16"]) == 0
    saved = json.loads((run / "config.json").read_text())
    assert saved["image_encoder"]["path"] == str(enc.resolve()) and len(saved["image_encoder"]["sha256"]) == 64
    assert saved["train"]["algorithm"]["encoder_steps"] == 1
    student = torch.load(run / "model_1.pt", weights_only=False)["student_state_dict"]
    for key, value in fitted.items():  # loaded, and frozen from the first update
        torch.testing.assert_close(student[f"encoder.frame_cnn.{key}"], value, rtol=0, atol=0)
    first = torch.load(run / "model_0.pt", weights_only=False)["student_state_dict"]
    assert any(not torch.equal(v, first[k]) for k, v in student.items() if k.startswith("mlp."))
    with pytest.raises(SystemExit) as e:  # a resume keeps its encoder
        train.main([*cmd, "--resume", "--image-encoder", str(enc)])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        encoder_pretrain.main(["fit", "--student", "dsm", "--data", str(tmp_path / "none.pt"), "--val",
                               str(enc), "--out", str(tmp_path / "y.pt")])
    assert e.value.code == 2
    capsys.readouterr()

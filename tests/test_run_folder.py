"""Run folders (dqwarp.run_folder): which checkpoints are kept, atomic saves, one TensorBoard writer, and the
checkpoint a resume takes when the newest one is torn."""

import json
import subprocess
import sys

import pytest
import torch

from dqwarp.run_folder import (
    RetentionConfig,
    checkpoint_problem,
    list_checkpoints,
    manage_checkpoints,
    newest_intact_checkpoint,
    prune_checkpoints,
    retained_iterations,
)


def _save(path, it=0):
    torch.save({"iter": it, "w": torch.zeros(256)}, path)
    return path


def test_retention_keeps_the_newest_and_every_mth():
    cfg = RetentionConfig(keep_last=3, keep_every=10)
    assert retained_iterations(range(35), cfg) == {10, 20, 30, 32, 33, 34}
    assert retained_iterations([0, 2, 4], cfg) == {0, 2, 4}  # fewer than keep_last: all
    assert retained_iterations(range(35), RetentionConfig(keep_last=1, keep_every=0)) == {34}
    with pytest.raises(ValueError):
        RetentionConfig(keep_last=0)
    with pytest.raises(ValueError):
        RetentionConfig(keep_every=-1)


def test_a_200_iteration_smoke_run_keeps_three_checkpoints():
    """The smoke preset saves every iteration (rsl-rl saves at every save_interval=2 and at the end of each
    2-iteration learn() chunk): 200 checkpoints of 13 MB, 2.6 GB, without pruning; the defaults keep 3 (39 MB,
    under the issue's 100 MB)."""
    kept = retained_iterations(range(200), RetentionConfig())
    assert kept == {197, 198, 199}
    assert len(kept) * 13.2e6 < 100e6


def test_prune_deletes_what_is_not_kept_and_stale_temporaries(tmp_path):
    for it in range(0, 12):
        (tmp_path / f"model_{it}.pt").write_bytes(b"x")
    (tmp_path / "model_12.pt.tmp").write_bytes(b"half")
    (tmp_path / "config.json").write_text("{}")
    gone = prune_checkpoints(tmp_path, RetentionConfig(keep_last=2, keep_every=5))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json", "model_10.pt", "model_11.pt", "model_5.pt"]
    assert len(gone) == 10  # nine checkpoints and the temporary file


def test_checkpoint_problem_names_what_is_wrong(tmp_path):
    good = _save(tmp_path / "good.pt")
    assert checkpoint_problem(good) is None
    assert checkpoint_problem(tmp_path / "none.pt") == "no such file"
    (tmp_path / "empty.pt").write_bytes(b"")
    assert checkpoint_problem(tmp_path / "empty.pt") == "empty file"
    torn = tmp_path / "torn.pt"
    torn.write_bytes(good.read_bytes()[:-100])
    assert checkpoint_problem(torn).startswith("truncated")
    (tmp_path / "lfs.pt").write_text("version https://git-lfs.github.com/spec/v1\noid sha256:abc\n")
    assert "Git LFS pointer" in checkpoint_problem(tmp_path / "lfs.pt")
    flipped = bytearray(good.read_bytes())
    at = flipped.find(b"data.pkl") + 200  # inside the first member's data, past its local header
    flipped[at] ^= 0xFF
    (tmp_path / "flipped.pt").write_bytes(bytes(flipped))
    assert checkpoint_problem(tmp_path / "flipped.pt") is not None


def test_resume_takes_the_newest_intact_checkpoint(tmp_path):
    for it in (2, 4, 6):
        _save(tmp_path / f"model_{it}.pt", it)
    data = (tmp_path / "model_6.pt").read_bytes()
    (tmp_path / "model_6.pt").write_bytes(data[: len(data) // 3])
    found, skipped = newest_intact_checkpoint(tmp_path)
    assert found == tmp_path / "model_4.pt"
    assert [p.name for p, _ in skipped] == ["model_6.pt"] and skipped[0][1].startswith("truncated")
    assert [p.name for p in list_checkpoints(tmp_path)] == ["model_2.pt", "model_4.pt", "model_6.pt"]
    assert newest_intact_checkpoint(tmp_path / "absent") == (None, [])


class _Logger:
    def __init__(self):
        self.writer = None
        self.opened = 0

    def init_logging_writer(self):
        self.opened += 1
        self.writer = object()


class _Runner:
    """The parts of rsl-rl's OnPolicyRunner that manage_checkpoints touches."""

    def __init__(self, fail_at=None):
        self.logger = _Logger()
        self.fail_at = fail_at

    def save(self, path, infos=None):
        if self.fail_at is not None and str(path).endswith(f"model_{self.fail_at}.pt.tmp"):
            with open(path, "wb") as fh:
                fh.write(b"PK\3\4 half")
            raise KeyboardInterrupt  # killed midway through the write
        _save(path)


def test_saves_are_atomic_and_pruned(tmp_path):
    runner = _Runner(fail_at=5)
    manage_checkpoints(runner, RetentionConfig(keep_last=2, keep_every=0))
    for it in range(5):
        runner.save(str(tmp_path / f"model_{it}.pt"))
    assert [p.name for p in list_checkpoints(tmp_path)] == ["model_3.pt", "model_4.pt"]
    with pytest.raises(KeyboardInterrupt):
        runner.save(str(tmp_path / "model_5.pt"))
    # the killed save left its temporary file, not a torn model_5.pt: the newest checkpoint is whole
    assert [p.name for p in list_checkpoints(tmp_path)] == ["model_3.pt", "model_4.pt"]
    assert newest_intact_checkpoint(tmp_path) == (tmp_path / "model_4.pt", [])
    runner.fail_at = None
    runner.save(str(tmp_path / "model_6.pt"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model_4.pt", "model_6.pt"]


def test_a_torn_later_checkpoint_does_not_displace_the_new_ones(tmp_path):
    """After a resume that skipped a torn model_100.pt, keep_last counts the checkpoints up to the one just saved:
    the torn file stays (until iteration 100 replaces it) and does not take the new checkpoint's place."""
    (tmp_path / "model_100.pt").write_bytes(b"torn")
    runner = _Runner()
    manage_checkpoints(runner, RetentionConfig(keep_last=1, keep_every=0))
    runner.save(str(tmp_path / "model_3.pt"))
    runner.save(str(tmp_path / "model_4.pt"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model_100.pt", "model_4.pt"]


def test_one_tensorboard_writer_per_runner():
    runner = _Runner()
    manage_checkpoints(runner, RetentionConfig())
    for _ in range(3):  # learn() opens the writer on every call
        runner.logger.init_logging_writer()
    assert runner.logger.opened == 1


@pytest.mark.slow
def test_training_resumes_past_a_torn_newest_checkpoint(tmp_path):
    """A smoke run, its newest checkpoint then cut in half (a kill during a save before saves were atomic): the
    resume warns once, takes the one before and trains on; the folder keeps --keep-last checkpoints and one
    TensorBoard event file per start."""
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "dqwarp.train", "--stage", "llp", "--preset", "smoke", "--run-dir", str(run)]
    cmd += ["--num-envs", "2", "--no-progress", "--keep-last", "2"]
    r = subprocess.run([*cmd, "--iterations", "4"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert [p.name for p in list_checkpoints(run)] == ["model_2.pt", "model_3.pt"]
    assert len(list(run.glob("events.out.tfevents.*"))) == 1
    data = (run / "model_3.pt").read_bytes()
    (run / "model_3.pt").write_bytes(data[: len(data) // 2])
    r = subprocess.run([*cmd, "--iterations", "6", "--resume"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    warnings = [line for line in r.stderr.splitlines() if line.startswith("dqwarp.train: warning:")]
    assert warnings == [
        "dqwarp.train: warning: skipping the torn checkpoint model_3.pt (truncated, or not a PyTorch checkpoint "
        "(not a complete zip archive)); resuming from model_2.pt"
    ]
    assert f"resumed from {run / 'model_2.pt'} (iteration 3)" in r.stdout
    assert [p.name for p in list_checkpoints(run)] == ["model_4.pt", "model_5.pt"]
    assert checkpoint_problem(run / "model_5.pt") is None
    assert torch.load(run / "model_5.pt", weights_only=False)["iter"] == 5
    assert len(list(run.glob("events.out.tfevents.*"))) == 2
    assert len(json.loads((run / "config.json").read_text())["commands"]) == 2

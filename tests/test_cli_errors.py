"""Every CLI refuses bad input before any start-up: one line ``dqwarp.<cli>: error: ...`` on stderr, exit status 2,
within a few seconds, and no file created or changed (issue 24's table, one test per row, as subprocesses run in
an empty working folder)."""

import hashlib
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dqwarp.cli import cuda_device_count

LIMIT_S = 3.0
"""Wall time a refusal may take (Python's start and the checks; the task build it avoids takes 15-40 s)."""


def _tree(root: Path) -> dict:
    """Everything under ``root``: relative path -> sha256 of a file's bytes, or None for a folder."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None
        for p in sorted(root.rglob("*"))
    }


def _refused(cli: str, *args, cwd: Path) -> str:
    """Run ``python -m dqwarp.<cli> ARGS`` in ``cwd`` and check the refusal; returns its line.

    Checks: exit status 2, nothing on stdout, exactly one stderr line ``dqwarp.<cli>: error: ...`` (no traceback),
    within :data:`LIMIT_S`, and every file under ``cwd`` as it was (none added, changed or removed).
    """
    before = _tree(cwd)
    t0 = time.monotonic()
    r = subprocess.run(
        [sys.executable, "-m", f"dqwarp.{cli}", *map(str, args)], capture_output=True, text=True, timeout=120, cwd=cwd
    )
    took = time.monotonic() - t0
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, (r.returncode, r.stdout[-1000:], r.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith(f"dqwarp.{cli}: error: "), r.stderr[-2000:]
    assert r.stdout == "", r.stdout[-1000:]
    assert took < LIMIT_S, f"refused after {took:.1f} s: {lines[0]}"
    assert _tree(cwd) == before, "the command changed the working folder"
    return lines[0]


@pytest.fixture
def work(tmp_path):
    """An empty working folder for the command."""
    d = tmp_path / "work"
    d.mkdir()
    return d


def _checkpoint(path: Path) -> Path:
    """A small but complete PyTorch checkpoint file."""
    import torch

    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"iter": 2, "weights": torch.arange(4096, dtype=torch.float32)}, path)
    return path


def _truncated(path: Path) -> Path:
    """A checkpoint cut in half, as a kill during a save leaves it."""
    _checkpoint(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


def test_export_usd_unknown_object_lists_the_valid_ids(work):
    line = _refused("export_usd", "--object", "999_nothing", "--out", "stage.usda", cwd=work)
    assert "'999_nothing'" in line and "055_baseball" in line and "011_banana" in line


@pytest.mark.parametrize("stage", ["llp", "bench"])
def test_eval_missing_checkpoint_is_named(work, stage):
    extra = ("--out", "out") if stage == "bench" else ()
    line = _refused("eval", "--stage", stage, "--checkpoint", "missing.pt", *extra, cwd=work)
    assert "--checkpoint missing.pt: no such file" in line


@pytest.mark.parametrize("kind", ["garbage", "truncated"])
def test_eval_unreadable_checkpoint_is_named(work, kind):
    path = work / "model.pt"
    if kind == "garbage":
        path.write_bytes(b"not a checkpoint\n" * 64)
    else:
        _truncated(path)
    line = _refused("eval", "--stage", "llp", "--checkpoint", path, cwd=work)
    assert f"--checkpoint {path}: truncated, or not a PyTorch checkpoint" in line


def test_train_resume_with_only_torn_checkpoints_names_them(work):
    run = work / "run"
    _truncated(run / "model_2.pt")
    (run / "model_4.pt").write_bytes(b"\0" * 100)
    (run / "config.json").write_text('{"stage": "llp", "preset": "smoke", "task": {}}')
    line = _refused("train", "--stage", "llp", "--run-dir", run, "--resume", cwd=work)
    assert f"no intact checkpoint in {run}" in line and "model_4.pt: truncated" in line and "model_2.pt" in line


@pytest.mark.skipif(cuda_device_count() > 0, reason="this machine has a CUDA device")
@pytest.mark.parametrize("cli", ["train", "render"])
def test_cuda_device_on_a_cpu_machine(work, cli):
    line = _refused(cli, "--device", "cuda", *(("--out", "out") if cli == "render" else ()), cwd=work)
    assert "--device cuda: this machine has no CUDA device" in line
    # train's default run folder (runs/llp_smoke_<time>) is not created: _refused checks the working folder


def test_train_negative_num_envs(work):
    line = _refused("train", "--num-envs", "-4", cwd=work)
    assert "argument --num-envs: must be an integer >= 1, got '-4'" in line


def test_train_resume_with_a_half_written_config_names_it(work):
    run = work / "run"
    _checkpoint(run / "model_2.pt")
    (run / "config.json").write_text('{"stage": "llp", "preset": "sm')
    line = _refused("train", "--stage", "llp", "--run-dir", run, "--resume", cwd=work)
    assert f"{run / 'config.json'} (the run's config) is not valid JSON" in line


@pytest.mark.parametrize("cli", ["eval", "train"])
def test_zero_num_envs(work, cli):
    line = _refused(cli, "--num-envs", "0", cwd=work)
    assert "argument --num-envs: must be an integer >= 1, got '0'" in line


def test_train_resume_on_an_empty_folder(work):
    (work / "run").mkdir()
    line = _refused("train", "--stage", "llp", "--run-dir", work / "run", "--resume", cwd=work)
    assert "holds no checkpoint" in line
    line = _refused("train", "--resume", cwd=work)
    assert "--resume needs --run-dir" in line


def test_eval_out_folder_with_results_needs_overwrite(work):
    out = work / "results"
    out.mkdir()
    for name in ("results.json", "results.md", "results.csv"):
        (out / name).write_text(f"earlier {name}\n")
    line = _refused("eval", "--levels", "0", "--out", out, cwd=work)
    assert f"--out {out} already holds results.csv, results.json, results.md: pass --overwrite" in line


def test_failed_resume_leaves_the_config_as_it_was(work):
    """A resume refused at its checkpoint does not add its command to config.json (``_refused`` compares every
    file's bytes before and after)."""
    run = work / "run"
    _truncated(run / "model_6.pt")
    (run / "config.json").write_text('{"stage": "llp", "preset": "smoke", "task": {}, "commands": ["first"]}\n')
    _refused("train", "--stage", "llp", "--run-dir", run, "--resume", "--iterations", "10", cwd=work)


def test_eval_zero_episodes_is_refused_at_once_with_one_reason(work):
    line = _refused("eval", "--stage", "llp", "--episodes", "0", cwd=work)
    assert line == "dqwarp.eval: error: argument --episodes: must be an integer >= 1, got '0'"
    line = _refused("eval", "--episodes-per-object", "0", "--out", "out", cwd=work)
    assert line.endswith("argument --episodes-per-object: must be an integer >= 1, got '0'")


@pytest.mark.parametrize(
    ("cli", "args", "message"),
    [
        ("eval", ["--levels", "7", "--out", "out"], "--levels: unknown level(s) [7]"),
        ("eval", ["--objects", "055_baseball", "058_golf_ball", "--out", "out"], "mix the splits"),
        ("eval", ["--stage", "llp", "--task", "max_steps=8"], "options of the benchmark"),
        ("eval", ["--policy", "mine"], "argument --policy: invalid choice: 'mine'"),
        ("render", ["--objects", "055_baseball,999_nothing", "--out", "out"], "unknown object '999_nothing'"),
        ("render", ["--worlds", "0", "--out", "out"], "argument --worlds: must be an integer >= 1"),
        ("export_usd", ["--out", "stage.txt"], "a USD file ends in .usda"),
        ("train", ["--device", "tpu"], "unknown device 'tpu'"),
        ("train", ["--keep-last", "0"], "argument --keep-last: must be an integer >= 1"),
        ("train", ["--workers", "-1"], "argument --workers: must be an integer >= 0"),
    ],
)
def test_other_refusals(work, cli, args, message):
    assert message in _refused(cli, *args, cwd=work)


def test_train_refuses_a_run_folder_with_checkpoints_without_resume(work):
    run = work / "run"
    _checkpoint(run / "model_2.pt")
    assert "already holds checkpoints: pass --resume" in _refused("train", "--stage", "llp", "--run-dir", run, cwd=work)


def test_require_device_names_the_devices_there_are(monkeypatch):
    """What ``--device cuda:N`` is told on a machine with two GPUs (the driver's count stubbed: no GPU here)."""
    from dqwarp import cli

    monkeypatch.setattr(cli, "cuda_device_count", lambda: 2)
    cli.require_device("cuda:1")
    cli.require_device("cpu")
    with pytest.raises(cli.UsageError, match=r"--device cuda:2: this machine has 2 CUDA device\(s\), cuda:0 to cuda:1"):
        cli.require_device("cuda:2")
    monkeypatch.setattr(cli, "cuda_device_count", lambda: 0)
    with pytest.raises(cli.UsageError, match="no CUDA device"):
        cli.require_device("cuda")


@pytest.mark.parametrize("cli", ["train", "eval", "render", "export_usd"])
def test_help_shows_set_defaults_only_and_no_rest_quotes(cli):
    r = subprocess.run([sys.executable, "-m", f"dqwarp.{cli}", "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith(f"usage: python -m dqwarp.{cli}"), r.stderr[-1000:]
    text = " ".join(r.stdout.split())
    assert "``" not in text and "(default: None)" not in text and "(default: False)" not in text
    assert "--verbose" in text and "(default: " in text


@pytest.mark.slow
def test_train_resume_from_a_foreign_checkpoint_is_one_line_and_keeps_the_config(work):
    """A complete PyTorch file that is not a policy checkpoint passes the checks before start-up and fails to load
    once the task is built (about 20 s): still one error line, exit status 2, and config.json as it was (the
    command is added to it only after the checkpoint has loaded)."""
    run = work / "run"
    _checkpoint(run / "model_2.pt")
    config = '{"stage": "llp", "preset": "smoke", "task": {"num_envs": 2}, "commands": ["first"]}\n'
    (run / "config.json").write_text(config)
    before = _tree(work)
    r = subprocess.run(
        [sys.executable, "-m", "dqwarp.train", "--stage", "llp", "--run-dir", str(run), "--resume", "--no-progress"],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=work,
    )
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-2000:]
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith(f"dqwarp.train: error: cannot load the checkpoint {run / 'model_2.pt'}: "), r.stderr
    assert "Traceback" not in r.stderr
    assert _tree(work) == before


def test_train_all_stages_checks_each_stage_folder(work):
    """With --stage all each stage runs in DIR/<stage>: checkpoints of the llp stage there refuse a run without
    --resume, and a torn one alone refuses a resume, as for --stage llp."""
    run = work / "run"
    _checkpoint(run / "llp" / "model_2.pt")
    assert "already holds checkpoints: pass --resume" in _refused("train", "--run-dir", run, cwd=work)
    (run / "llp" / "model_2.pt").write_bytes(b"PK\x03\x04 torn")
    assert "no intact checkpoint" in _refused("train", "--run-dir", run, "--resume", cwd=work)

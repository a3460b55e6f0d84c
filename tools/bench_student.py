"""CPU cost per sample of the vision students' forward and forward + backward (dqwarp.models).

For each student (``dsm``: :class:`dqwarp.models.dsm.DSMStudent`, ``cnn_gru``:
:class:`dqwarp.models.cnn_gru.CNNGRUStudent`), batch size, torch thread count and memory format (contiguous or
channels-last convolutions), on random observations shaped like dqwarp's groups (``proprio`` (B, 67), ``images``
(B, 12, 54, 96), a quarter of the pixels on the mask):

* ``forward``: eval mode, no autograd (a rollout step);
* ``train``: train mode, forward, MSE to a random 9-D label, backward and an Adam step (one distillation
  mini-batch step; the GRU runs one step from a zero state).

Each cell reports wall and process CPU milliseconds per sample (median over ``--repeats`` timed iterations after
one warm-up). CPU time sums the threads' time; on a loaded machine wall time includes waiting for a core, so the
load average before and after is recorded. Prints JSON (and writes it with ``--json``) and a one-line summary.
Usage::

    python tools/bench_student.py --batch-sizes 8 32 --threads 1 2 --json docs/bench_student.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MODELS = ("dsm", "cnn_gru")


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or the platform's processor string."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def make_obs(batch: int, seed: int = 0):
    """Random observations with dqwarp's student groups, batch ``batch``."""
    import torch
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    images = (torch.rand(batch, 12, 54, 96, generator=g) > 0.75).float()
    images[:, 1::2] *= torch.rand(batch, 6, 54, 96, generator=g)
    proprio = torch.randn(batch, 67, generator=g)
    return TensorDict({"proprio": proprio, "images": images}, batch_size=[batch])


def make_model(name: str, obs, channels_last: bool):
    """The student ``name`` built on ``obs``, its convolutions channels-last if asked."""
    import torch

    from dqwarp.models.cnn_gru import CNNGRUStudent
    from dqwarp.models.dsm import DSMStudent

    cls = {"dsm": DSMStudent, "cnn_gru": CNNGRUStudent}[name]
    model = cls(obs, {"student": ["proprio", "images"]}, "student", 9, channels_last=channels_last)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    return model


def _time(fn, repeats: int) -> tuple[float, float]:
    """Median wall and CPU seconds of ``fn`` over ``repeats`` calls, after one warm-up call."""
    fn()
    walls, cpus = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


def measure(name: str, batch: int, threads: int, channels_last: bool, repeats: int) -> dict:
    """One cell: per-sample forward and train-step cost [ms] of student ``name``."""
    import torch

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    obs = make_obs(batch)
    model = make_model(name, obs, channels_last)
    label = torch.randn(batch, 9)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)

    def forward():
        model.reset()
        with torch.no_grad():
            model(obs)

    def train_step():
        model.reset()
        loss = torch.nn.functional.mse_loss(model(obs), label)
        opt.zero_grad()
        loss.backward()
        opt.step()

    model.eval()
    fw_wall, fw_cpu = _time(forward, repeats)
    model.train()
    tr_wall, tr_cpu = _time(train_step, repeats)
    ms = 1e3 / batch
    return {
        "model": name,
        "batch": batch,
        "threads": threads,
        "channels_last": channels_last,
        "parameters": sum(p.numel() for p in model.parameters()),
        "forward_wall_ms_per_sample": fw_wall * ms,
        "forward_cpu_ms_per_sample": fw_cpu * ms,
        "train_wall_ms_per_sample": tr_wall * ms,
        "train_cpu_ms_per_sample": tr_cpu * ms,
    }


def run(models, batch_sizes, threads, formats, repeats) -> dict:
    """All cells, with the machine and the load average before and after."""
    import torch

    load0 = os.getloadavg()
    rows = [measure(m, b, t, cl, repeats) for m in models for b in batch_sizes for t in threads for cl in formats]
    return {
        "machine": {
            "cpu": cpu_name(),
            "cores": os.cpu_count(),
            "torch": torch.__version__,
            "python": platform.python_version(),
            "load_average_before": list(load0),
            "load_average_after": list(os.getloadavg()),
        },
        "repeats": repeats,
        "rows": rows,
    }


def summary(result: dict) -> str:
    """One line: per model, the cheapest train step per sample (wall) and its cell."""
    parts = []
    for m in dict.fromkeys(r["model"] for r in result["rows"]):
        best = min((r for r in result["rows"] if r["model"] == m), key=lambda r: r["train_wall_ms_per_sample"])
        parts.append(
            f"{m}: train {best['train_wall_ms_per_sample']:.1f} ms/sample wall "
            f"(B {best['batch']}, {best['threads']} threads, channels_last {best['channels_last']}), "
            f"forward {best['forward_wall_ms_per_sample']:.1f}"
        )
    return "; ".join(parts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS), help="students to measure")
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=[8, 32], help="batch sizes")
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2], help="torch intra-op thread counts")
    parser.add_argument(
        "--memory-format",
        nargs="+",
        choices=("contiguous", "channels_last"),
        default=["contiguous", "channels_last"],
        help="convolution memory formats",
    )
    parser.add_argument("--repeats", type=int, default=3, help="timed iterations per cell (median reported)")
    parser.add_argument("--json", type=Path, default=None, help="also write the JSON here")
    parser.add_argument("--test", action="store_true", help="a tiny run (batch 2, 1 thread) with sanity checks")
    args = parser.parse_args(argv)
    if min(args.batch_sizes) < 1 or min(args.threads) < 1 or args.repeats < 1:
        parser.error("batch sizes, threads and repeats must be >= 1")
    sys.path.insert(0, str(REPO))
    if args.test:
        args.batch_sizes, args.threads, args.memory_format, args.repeats = [2], [1], ["contiguous"], 1
    formats = [f == "channels_last" for f in args.memory_format]
    result = run(args.models, args.batch_sizes, args.threads, formats, args.repeats)
    if args.test:
        for row in result["rows"]:
            assert row["parameters"] > 5_000_000, row
            assert 0 < row["forward_cpu_ms_per_sample"] < row["train_cpu_ms_per_sample"], row
    text = json.dumps(result, indent=2)
    print(text)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    print(summary(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())

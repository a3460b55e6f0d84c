"""Cost of one PPO mini-batch of the LLP's networks on this CPU: forward + backward, fp32 against bf16 autocast, and
Adam's step in its three implementations, in one run.

The LLP stage's PPO update (``dqwarp.train``, 1024 worlds x 24 steps, 5 epochs x 4 mini-batches of 6,144 samples)
is most of a training iteration; this separates its parts. The networks are the LLP's actor (737 -> 512 -> 256 ->
128 -> 12, ELU) and critic (758 -> ... -> 1); the loss is a stand-in (squares of the outputs), so the figures are
the networks' passes, not rsl-rl's bookkeeping.

Run ``python tools/bench_ppo_update.py [--batch 6144] [--threads 2] [--repeats 10] [--json PATH]``; it prints the
JSON (``settings``; ``fwd_bwd_ms`` per precision, median of the repeats after 2 untimed; ``adam_step_ms`` per
Adam variant; ``bf16_speedup``) and a one-line summary.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path


def _mlp(torch, n_in: int, n_out: int):
    layers, dims = [], [n_in, 512, 256, 128]
    for a, b in zip(dims[:-1], dims[1:], strict=True):
        layers += [torch.nn.Linear(a, b), torch.nn.ELU()]
    return torch.nn.Sequential(*layers, torch.nn.Linear(128, n_out))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=6144, help="samples per mini-batch")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument("--repeats", type=int, default=10, help="timed passes (after 2 untimed)")
    ap.add_argument("--json", type=Path, default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    if args.batch < 1 or args.threads < 1 or args.repeats < 1:
        ap.error("--batch, --threads and --repeats must be >= 1")
    import torch

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    nets = torch.nn.ModuleList([_mlp(torch, 737, 12), _mlp(torch, 758, 1)])
    x, y = torch.randn(args.batch, 737), torch.randn(args.batch, 758)

    def timed(fn) -> float:
        times = []
        for k in range(args.repeats + 2):
            t0 = time.perf_counter()
            fn()
            if k >= 2:
                times.append(time.perf_counter() - t0)
        return 1e3 * statistics.median(times)

    def passes(bf16: bool):
        def run():
            nets.zero_grad()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                loss = nets[0](x).float().square().mean() + nets[1](y).float().square().mean()
            loss.backward()

        return run

    fwd_bwd = {"fp32": timed(passes(False)), "bf16_autocast": timed(passes(True))}
    passes(False)()  # gradients to step with
    adam = {}
    for name, kw in (("single_tensor", {"foreach": False}), ("foreach", {"foreach": True}), ("fused", {"fused": True})):
        opt = torch.optim.Adam(nets.parameters(), lr=1e-5, **kw)
        adam[name] = timed(opt.step)
    out = {
        "benchmark": "bench_ppo_update",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": {"platform": platform.platform(), "processor": platform.processor()},
        "torch": torch.__version__,
        "settings": {"batch": args.batch, "threads": args.threads, "repeats": args.repeats},
        "parameters": sum(p.numel() for p in nets.parameters()),
        "fwd_bwd_ms": {k: round(v, 2) for k, v in fwd_bwd.items()},
        "adam_step_ms": {k: round(v, 3) for k, v in adam.items()},
        "bf16_speedup": round(fwd_bwd["fp32"] / fwd_bwd["bf16_autocast"], 2),
    }
    text = json.dumps(out, indent=1)
    print(text)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    print(
        f"bench_ppo_update: batch {args.batch}, {args.threads} threads: fwd+bwd fp32 {fwd_bwd['fp32']:.1f} ms, "
        f"bf16 {fwd_bwd['bf16_autocast']:.1f} ms ({out['bf16_speedup']}x); Adam {adam['single_tensor']:.2f} / "
        f"{adam['foreach']:.2f} / {adam['fused']:.2f} ms (single / foreach / fused)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

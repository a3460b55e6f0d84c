"""Batch-1 CPU latency of exported policies (``python -m dqwarp.export_policy``), TorchScript and ONNX Runtime.

``python tools/bench_policy.py EXPORT_DIR [EXPORT_DIR ...] --json docs/bench_policy.json`` loads each folder's
``policy.pt`` (``torch.jit.load``) and ``policy.onnx`` (ONNX Runtime, CPU provider), feeds batch-1 inputs of the
shapes in its ``export.json`` (random: the latency of these networks does not depend on the values; a recurrent
policy's ``h_in`` is zeros), and times ``--repeats`` calls after ``--warmup`` per runtime and thread count
(``--threads``: torch's intra-op threads / ONNX Runtime's ``intra_op_num_threads``). Reports the median and the 90th
percentile in milliseconds of wall time, with the machine (CPU model, cores, load average before and after: a loaded
machine inflates the figures). Prints JSON (and writes it with ``--json``) and one summary line per policy.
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

from bench_student import cpu_name  # tools/ is the script's directory, first on sys.path


def _times(fn, warmup: int, repeats: int) -> dict:
    for _ in range(warmup):
        fn()
    ms = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ms.append(1e3 * (time.perf_counter() - t0))
    ms.sort()
    return {"median_ms": statistics.median(ms), "p90_ms": ms[int(0.9 * (len(ms) - 1))], "repeats": repeats}


def bench_export(folder: Path, threads: list[int], warmup: int, repeats: int) -> dict:
    """Latencies of one export folder: ``{"torchscript": {threads: stats}, "onnxruntime": {threads: stats}}``."""
    import numpy as np
    import onnxruntime as ort
    import torch

    info = json.loads((folder / "export.json").read_text())
    g = torch.Generator().manual_seed(0)
    inputs = [torch.rand(1, *i["shape"], generator=g) for i in info["inputs"]]
    out = {"folder": str(folder), "stage": info["stage"], "checkpoint": info["checkpoint"], "inputs": info["inputs"]}
    out["torchscript"], out["onnxruntime"] = {}, {}
    model = torch.jit.load(str(folder / "policy.pt"))
    model.eval()
    for n in threads:
        torch.set_num_threads(n)

        def run_jit():
            with torch.inference_mode():
                model(*inputs)

        out["torchscript"][str(n)] = _times(run_jit, warmup, repeats)
        so = ort.SessionOptions()
        so.intra_op_num_threads = n
        session = ort.InferenceSession(str(folder / "policy.onnx"), so, providers=["CPUExecutionProvider"])
        feeds = {}
        by_name = {i["name"]: x.numpy() for i, x in zip(info["inputs"], inputs, strict=True)}
        for arg in session.get_inputs():
            if arg.name in by_name:
                feeds[arg.name] = by_name[arg.name]
            else:  # a recurrent policy's hidden state
                feeds[arg.name] = np.zeros([d if isinstance(d, int) else 1 for d in arg.shape], dtype=np.float32)
        out["onnxruntime"][str(n)] = _times(lambda s=session, f=feeds: s.run(None, f), warmup, repeats)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tools/bench_policy.py", description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path, help="export folders (policy.pt, policy.onnx, export.json)")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts")
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=100)
    ap.add_argument("--json", type=Path, default=None, help="write the JSON here too")
    args = ap.parse_args(argv)
    for folder in args.folders:
        if not (folder / "export.json").is_file():
            print(f"tools/bench_policy.py: error: {folder} has no export.json (python -m dqwarp.export_policy)",
                  file=sys.stderr)
            return 2
    import onnxruntime
    import torch

    load_before = os.getloadavg()
    results = [bench_export(f, args.threads, args.warmup, args.repeats) for f in args.folders]
    report = {
        "machine": {"cpu": cpu_name(), "cores": os.cpu_count(), "load_before": load_before,
                    "load_after": os.getloadavg(), "python": platform.python_version(),
                    "torch": torch.__version__, "onnxruntime": onnxruntime.__version__},
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "batch": 1,
        "policies": results,
    }
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    for r in results:
        cells = ", ".join(
            f"{rt} {n} thr {r[rt][n]['median_ms']:.2f} ms" for rt in ("torchscript", "onnxruntime") for n in r[rt]
        )
        print(f"[bench_policy] {r['stage']} {r['folder']}: median batch-1 latency {cells}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

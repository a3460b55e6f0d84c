"""``python -m dqwarp.export_policy``: a trained teacher or student as TorchScript and ONNX, checked on recorded
observations.

``python -m dqwarp.export_policy --stage teacher|student --checkpoint PATH --out DIR`` writes into ``DIR``:

* ``policy.pt``: TorchScript (``torch.jit.load``); inputs the raw observation groups as separate tensors, in the
  order of ``export.json``'s ``inputs`` (teacher: ``teacher`` (B, 86), ``grasps`` (B, 330), ``object_feature``
  (B, 1024), or without ``grasps`` for the variants without GFM; student: ``proprio`` (B, 67), ``images``
  (B, 12, 54, 96)); output the deterministic action (B, 9). A recurrent student keeps its hidden state inside
  (``reset()`` zeroes it).
* ``policy.onnx``: ONNX (opset 18), the same inputs at batch 1; a recurrent student takes ``h_in`` and gives
  ``h_out`` besides the actions.
* ``export.json``: the checkpoint and its sha256, the inputs and their shapes, and the check: the benchmark task is
  built as the run was trained (rendered for a student), run for ``--record-steps`` high-level steps driven by the
  module, and the exported models' actions on those recorded observations are compared with the module's
  (``max_abs_diff`` per format); above ``--tolerance`` (1e-5) the command fails with exit status 1.

The models' own ``as_jit`` / ``as_onnx`` (``dqwarp.models``) are used: rsl-rl's inherited ones copy only the MLP
head, which does not fit a model with its own encoder (``reference/TEACHER_STUDENT.md`` 3.6).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from dqwarp.cli import ArgumentParser, UsageError, at_least, cli_main

__all__ = ["export_policy", "main"]

STAGES = ("teacher", "student")


def _task(stage: str, config_json: Path, num_envs: int, seed: int):
    """The benchmark task as the run was trained (the task fields of its ``config_json``; rendered for a student),
    ``num_envs`` worlds."""
    from dqwarp.run_folder import saved_task_fields
    from dqwarp.tasks.dqbench import BenchConfig, BenchTask, make_bench_cfg

    fields = saved_task_fields(config_json, exclude=("num_envs", "device", "seed", "world_offset"), cfg_cls=BenchConfig)
    fields["render"] = stage == "student"
    return BenchTask(make_bench_cfg(num_envs=num_envs, seed=seed, **fields))


def export_policy(
    stage: str,
    checkpoint: str | Path,
    out: str | Path,
    *,
    record_steps: int = 8,
    num_envs: int = 4,
    seed: int = 100,
    tolerance: float = 1e-5,
) -> dict:
    """Export a teacher or student checkpoint (see the module docstring) and check it; returns ``export.json``'s
    content.

    Raises:
        FileNotFoundError, ValueError: for a checkpoint that is missing or not of ``stage``.
    """
    import onnxruntime as ort
    import torch

    from dqwarp.evaluation import file_sha256
    from dqwarp.policies.teacher import load_run_model, run_config

    checkpoint = Path(checkpoint)
    run_config(checkpoint, stage)  # a checkpoint of that stage, beside its config.json
    t0 = time.time()
    task = _task(stage, checkpoint.parent / "config.json", num_envs, seed)
    obs = task.get_observations()
    model = load_run_model(checkpoint, obs, stage)
    recurrent = bool(getattr(model, "is_recurrent", False))
    # record observations with the module driving the task
    recorded, actions = [], []
    with torch.inference_mode():
        model.reset(torch.ones(num_envs, dtype=torch.bool))
    for _ in range(record_steps):
        with torch.inference_mode():
            a = model(obs)
        recorded.append(obs.clone())
        actions.append(a.clone())
        obs, _, dones, _ = task.step(a)
        if recurrent and bool(dones.any()):
            break  # the exported recurrent policies reset all worlds at once: compare up to the first episode end
        with torch.inference_mode():
            model.reset(dones)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jit_module = model.as_jit().to("cpu").eval()
    scripted = torch.jit.script(jit_module)
    scripted.save(str(out / "policy.pt"))
    onnx_module = model.as_onnx().to("cpu").eval()
    torch.onnx.export(
        onnx_module,
        onnx_module.get_dummy_inputs(),
        str(out / "policy.onnx"),
        export_params=True,
        opset_version=18,
        input_names=onnx_module.input_names,
        output_names=onnx_module.output_names,
    )
    names = list(onnx_module.input_names)

    loaded = torch.jit.load(str(out / "policy.pt"))
    loaded.reset()
    session = ort.InferenceSession(str(out / "policy.onnx"), providers=["CPUExecutionProvider"])
    declared = {i.name for i in session.get_inputs()}  # the exporter drops an input the graph does not use
    jit_diff = onnx_diff = 0.0
    hidden = None
    if recurrent:
        layers, size = onnx_module.num_layers, onnx_module.hidden_size
        hidden = [torch.zeros(layers, 1, size).numpy() for _ in range(num_envs)]
    for o, ref in zip(recorded, actions, strict=True):
        args = model.export_inputs(o)
        with torch.no_grad():
            jit_diff = max(jit_diff, float((loaded(*args) - ref).abs().max()))
        for i in range(num_envs):
            feeds = {n: a[i : i + 1].numpy() for n, a in zip(names, args, strict=False) if n in declared}
            if recurrent:
                feeds["h_in"] = hidden[i]
                act, hidden[i] = session.run(None, feeds)
            else:
                (act,) = session.run(None, feeds)
            onnx_diff = max(onnx_diff, float(abs(act - ref[i : i + 1].numpy()).max()))
    report = {
        "stage": stage,
        "checkpoint": str(checkpoint),
        "checkpoint_sha256": file_sha256(checkpoint),
        "inputs": [
            {"name": n, "shape": list(t.shape[1:])}
            for n, t in zip(names, model.export_inputs(recorded[0]), strict=False)  # h_in (recurrent ONNX) aside
        ],
        "recurrent": recurrent,
        "files": {"torchscript": "policy.pt", "onnx": "policy.onnx"},
        "check": {
            "observations": f"{len(recorded)} high-level steps x {num_envs} worlds of the run's task, seed {seed}, "
            "driven by the module",
            "max_abs_diff": {"torchscript": jit_diff, "onnx": onnx_diff},
            "tolerance": tolerance,
            "passed": max(jit_diff, onnx_diff) <= tolerance,
        },
        "wall_s": round(time.time() - t0, 1),
    }
    (out / "export.json").write_text(json.dumps(report, indent=1) + "\n")
    return report


def _parser():
    ap = ArgumentParser("export_policy", description=__doc__.splitlines()[0])
    ap.add_argument("--stage", choices=STAGES, required=True, help="the checkpoint's stage")
    ap.add_argument("--checkpoint", required=True, help="a teacher or student run's model_<it>.pt")
    ap.add_argument("--out", required=True, help="folder for policy.pt, policy.onnx and export.json")
    ap.add_argument("--record-steps", type=at_least(1), default=8, help="high-level steps recorded for the check")
    ap.add_argument("--num-envs", type=at_least(1), default=4, help="worlds of the recording task")
    ap.add_argument("--seed", type=int, default=100, help="seed of the recording task")
    ap.add_argument("--tolerance", type=float, default=1e-5, help="largest admissible max abs action difference")
    ap.add_argument("--verbose", action="store_true", help="Warp's start-up and module-load log")
    return ap


@cli_main("export_policy")
def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    checkpoint = Path(args.checkpoint)
    from dqwarp.policies.teacher import run_config

    try:
        run_config(checkpoint, args.stage)
    except (FileNotFoundError, ValueError) as e:
        raise UsageError(f"--checkpoint: {e}") from None
    from dqwarp.warp_setup import init_warp

    init_warp(verbose=args.verbose)
    report = export_policy(
        args.stage,
        checkpoint,
        args.out,
        record_steps=args.record_steps,
        num_envs=args.num_envs,
        seed=args.seed,
        tolerance=args.tolerance,
    )
    diff = report["check"]["max_abs_diff"]
    print(
        f"[dqwarp.export_policy] {args.stage} -> {args.out}/policy.pt, policy.onnx; max abs action difference on "
        f"recorded observations: TorchScript {diff['torchscript']:.2e}, ONNX {diff['onnx']:.2e} "
        f"(tolerance {args.tolerance:g}): {'ok' if report['check']['passed'] else 'FAILED'}",
        flush=True,
    )
    return 0 if report["check"]["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())

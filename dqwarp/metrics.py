"""DQ-Bench metrics: aggregation of finished episodes into GSR / OSSR / TSC and the report files.

Pure numpy and stdlib (matplotlib, imported lazily, for the plots); independent of the simulator. The simulator's
kernels produce per-episode arrays, :func:`records_from_arrays` turns them into validated :class:`EpisodeRecord`
objects, :func:`summarize` reduces them per level, split and category (per seed, then mean and std over seeds), and
:func:`write_reports` writes ``results.json``, ``results.md``, ``results.csv`` and PNG plots. Definitions and the
reasoning behind them: ``docs/metrics.md``.

Example:
    >>> from dqwarp.metrics import EpisodeRecord, summarize
    >>> rec = EpisodeRecord(level=1, split="seen", object_id="055_baseball", category="ball", seed=0, success=True,
    ...     one_shot=True, steps_to_success=30, attempts=1, dropped=False, fell_off=False, robot_fell=False,
    ...     time_out=False, steps=30)
    >>> summarize([rec])["levels"]["1"]["seen"]["gsr"]
    {'mean': 1.0, 'std': 0.0}
"""

from __future__ import annotations

import csv
import io
import json
import math
import operator
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "OUTCOMES",
    "RECORD_SPLITS",
    "REQUIRED_META",
    "EpisodeRecord",
    "RECORD_FIELDS",
    "episode_metrics",
    "load_records",
    "markdown_report",
    "records_from_arrays",
    "summarize",
    "write_reports",
]

RECORD_SPLITS = ("seen", "unseen")
"""Splits an episode can belong to; ``summarize`` adds ``"all"`` (both pooled) when both are present."""
OUTCOMES = ("dropped", "fell_off", "robot_fell", "time_out")
"""Episode outcome flags reported as rates (``"outcomes"`` of a summary cell)."""
REQUIRED_META = ("command", "commit", "policy", "date")
"""Keys ``write_reports`` needs in ``meta``."""

_BOOL_FIELDS = ("success", "one_shot", "dropped", "fell_off", "robot_fell", "time_out")
_INT_FIELDS = (
    "steps_to_success",
    "attempts",
    "steps",
    "world",
    "episode_index",
    "first_lift_step",
    "steps_to_hold_end",
)
_SPLIT_ORDER = ("seen", "unseen", "all")
_SPLIT_TITLES = {"seen": "Seen objects", "unseen": "Unseen objects", "all": "All objects (seen + unseen)"}


@dataclass(frozen=True, kw_only=True)
class EpisodeRecord:
    """One finished DQ-Bench episode.

    Construction checks the fields' types and their consistency and raises ``ValueError`` naming the episode (level,
    split, object, seed) otherwise: ``one_shot`` implies ``success``; ``steps_to_success >= 0`` if and only if
    ``success`` (and then ``steps_to_success <= steps``); a success excludes ``fell_off``.

    Attributes:
        level: difficulty level, 1..4 (any integer >= 1 is accepted).
        split: ``"seen"`` or ``"unseen"``.
        object_id: YCB identifier, e.g. ``"055_baseball"``.
        category: analysis category of the object (the manifest's ``category``).
        seed: evaluation seed the episode ran under.
        success: the episode ended in a successful grasp.
        one_shot: the success came from the first grasp attempt, without re-approach.
        steps_to_success: high-level steps from the episode start to the first step of the successful hold (the
            paper's TSC); -1 if none.
        attempts: grasp attempts in the episode.
        dropped: the object was dropped after being grasped.
        fell_off: the object fell off the platform.
        robot_fell: the robot fell.
        time_out: the episode reached its step limit.
        steps: episode length [high-level steps].
        world: the world that ran the episode (-1: not recorded); a table does not depend on it.
        episode_index: index of the episode among its (level, object) pair's in the schedule (-1: not recorded).
        first_lift_step: first step the object was above its rest height by the lift margin (-1: never).
        steps_to_hold_end: step at which the success was declared, the end of the hold (-1 without success).
    """

    level: int
    split: str
    object_id: str
    category: str
    seed: int
    success: bool
    one_shot: bool
    steps_to_success: int
    attempts: int
    dropped: bool
    fell_off: bool
    robot_fell: bool
    time_out: bool
    steps: int
    world: int = -1
    episode_index: int = -1
    first_lift_step: int = -1
    steps_to_hold_end: int = -1

    def __post_init__(self) -> None:
        # Checks only, no mutation: a record that exists is a valid record.
        problems = _record_problems(self)
        if problems:
            raise ValueError(f"invalid episode ({self._label()}): {'; '.join(problems)}")

    def _label(self) -> str:
        return f"level {self.level!r}, {self.split!r}, {self.object_id!r}, seed {self.seed!r}"


RECORD_FIELDS = (
    "seed",
    "split",
    "level",
    "object",
    "category",
    "world",
    "episode_index",
    "success",
    "one_shot",
    "attempts",
    "steps_to_success",
    "steps_to_hold_end",
    "first_lift_step",
    "steps",
    "dropped",
    "fell_off",
    "robot_fell",
    "time_out",
)
"""Columns of a per-episode record in ``results.json`` (``episodes``) and ``episodes.csv``; ``object`` is
:attr:`EpisodeRecord.object_id`."""


def _record_row(rec: EpisodeRecord) -> dict:
    return {name: getattr(rec, "object_id" if name == "object" else name) for name in RECORD_FIELDS}


def load_records(results: str | Path | Mapping) -> list[EpisodeRecord]:
    """The episode records of a ``results.json`` (a path or its parsed content), validated again.

    Raises:
        ValueError: If the file holds no ``episodes`` list or a record is invalid (naming its index).
    """
    data = results if isinstance(results, Mapping) else json.loads(Path(results).read_text())
    rows = data.get("episodes")
    if not isinstance(rows, list) or not rows:
        raise ValueError("load_records: the results hold no per-episode records (an 'episodes' list)")
    out = []
    for i, row in enumerate(rows):
        try:
            kw = {("object_id" if k == "object" else k): v for k, v in row.items()}
            out.append(EpisodeRecord(**kw))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"load_records: episode {i}: {exc}") from None
    return out


def _is_int(value) -> bool:
    if isinstance(value, bool | np.bool_):
        return False
    try:
        operator.index(value)
    except TypeError:
        return False
    return True


def _record_problems(rec: EpisodeRecord) -> list[str]:
    problems = []
    for name in ("level", "seed", *_INT_FIELDS):
        if not _is_int(getattr(rec, name)):
            problems.append(f"{name} must be an integer, got {getattr(rec, name)!r}")
    for name in _BOOL_FIELDS:
        if not isinstance(getattr(rec, name), bool | np.bool_):
            problems.append(f"{name} must be a bool, got {getattr(rec, name)!r}")
    for name in ("object_id", "category"):
        if not isinstance(getattr(rec, name), str) or not getattr(rec, name):
            problems.append(f"{name} must be a non-empty string, got {getattr(rec, name)!r}")
    if rec.split not in RECORD_SPLITS:
        problems.append(f"split must be one of {RECORD_SPLITS}, got {rec.split!r}")
    if problems:  # the consistency checks below need well-typed fields
        return problems
    if rec.level < 0:
        problems.append(f"level must be >= 0 (0 is the static debugging level), got {rec.level}")
    if rec.steps < 0 or rec.attempts < 0:
        problems.append(f"steps and attempts must be >= 0, got steps={rec.steps}, attempts={rec.attempts}")
    if rec.one_shot and not rec.success:
        problems.append("one_shot without success")
    if rec.success and rec.steps_to_success < 0:
        problems.append(f"success with steps_to_success={rec.steps_to_success} (must be >= 0)")
    if not rec.success and rec.steps_to_success != -1:
        problems.append(f"no success but steps_to_success={rec.steps_to_success} (must be -1)")
    if rec.success and rec.steps_to_success > rec.steps:
        problems.append(f"steps_to_success={rec.steps_to_success} > steps={rec.steps}")
    if rec.success and rec.fell_off:
        problems.append("success and fell_off together")
    if rec.steps_to_hold_end != -1 and (not rec.success or rec.steps_to_hold_end < rec.steps_to_success):
        problems.append(
            f"steps_to_hold_end={rec.steps_to_hold_end} needs a success and steps_to_success <= it "
            f"(steps_to_success={rec.steps_to_success})"
        )
    return problems


def _as_column(name: str, value, n: int, kind: str) -> np.ndarray:
    """Broadcast a scalar or check a (n,) array; kind is "bool", "int" or "str"."""
    arr = np.asarray(value)
    if arr.ndim == 0:
        arr = np.full(n, arr.item(), dtype=arr.dtype)
    if arr.shape != (n,):
        raise ValueError(f"records_from_arrays: {name} has shape {arr.shape}, expected ({n},) or a scalar")
    if kind == "bool":
        if arr.dtype == np.bool_:
            return arr
        if np.issubdtype(arr.dtype, np.integer) and np.isin(arr, (0, 1)).all():
            return arr.astype(bool)
        raise ValueError(f"records_from_arrays: {name} must be bool (or integer 0/1), got dtype {arr.dtype}")
    if kind == "int":
        if np.issubdtype(arr.dtype, np.integer) and arr.dtype != np.bool_:
            return arr.astype(np.int64)
        raise ValueError(f"records_from_arrays: {name} must have an integer dtype, got {arr.dtype}")
    if arr.dtype.kind not in "UO" or not all(isinstance(v, str) for v in arr.tolist()):
        raise ValueError(f"records_from_arrays: {name} must hold strings, got dtype {arr.dtype}")
    return arr


def records_from_arrays(
    *,
    level,
    split,
    seed,
    object_id,
    success,
    one_shot,
    steps_to_success,
    attempts,
    dropped,
    fell_off,
    robot_fell,
    time_out,
    steps,
    category=None,
) -> list[EpisodeRecord]:
    """Build episode records from per-episode arrays (what the benchmark kernels produce).

    Every argument is a (N,) array (numpy, or anything ``np.asarray`` takes, e.g. a CPU torch tensor) or a scalar that
    applies to all N episodes; N is the length of ``success``.

    Args:
        level: level of each episode, integer.
        split: ``"seen"`` / ``"unseen"``, string.
        seed: evaluation seed, integer.
        object_id: YCB id of each episode's object, string (map the simulator's object indices to ids first).
        success, one_shot, dropped, fell_off, robot_fell, time_out: flags, bool (or integer 0/1).
        steps_to_success, attempts, steps: counts, integer; ``steps_to_success`` is -1 without success.
        category: object category, string; default: looked up in the object manifest by ``object_id``.

    Returns:
        One record per episode, in array order.

    Raises:
        ValueError: on a wrong shape or dtype (naming the argument), an object id not in the manifest (when
            ``category`` is not given), or an inconsistent episode (naming its index and its fields).
    """
    shape = np.shape(success)
    if len(shape) != 1:
        raise ValueError(f"records_from_arrays: success must be a 1-D array, got shape {shape}")
    n = shape[0]
    cols = {
        "level": _as_column("level", level, n, "int"),
        "seed": _as_column("seed", seed, n, "int"),
        "split": _as_column("split", split, n, "str"),
        "object_id": _as_column("object_id", object_id, n, "str"),
    }
    for name, value in (
        ("success", success),
        ("one_shot", one_shot),
        ("dropped", dropped),
        ("fell_off", fell_off),
        ("robot_fell", robot_fell),
        ("time_out", time_out),
    ):
        cols[name] = _as_column(name, value, n, "bool")
    for name, value in (("steps_to_success", steps_to_success), ("attempts", attempts), ("steps", steps)):
        cols[name] = _as_column(name, value, n, "int")
    if category is None:
        from dqwarp.objects import load_manifest

        lookup = {spec.ycb_id: spec.category for spec in load_manifest()}
        unknown = sorted({oid for oid in cols["object_id"].tolist() if oid not in lookup})
        if unknown:
            raise ValueError(f"records_from_arrays: object ids not in the manifest: {unknown}; pass category=")
        cols["category"] = np.array([lookup[oid] for oid in cols["object_id"].tolist()])
    else:
        cols["category"] = _as_column("category", category, n, "str")
    lists = {name: col.tolist() for name, col in cols.items()}  # numpy scalars -> Python bool / int / str
    records = []
    for i in range(n):
        try:
            records.append(EpisodeRecord(**{name: lists[name][i] for name in lists}))
        except ValueError as exc:
            raise ValueError(f"episode {i}: {exc}") from None
    return records


def episode_metrics(records: Sequence[EpisodeRecord]) -> dict[str, float]:
    """GSR, OSSR and TSC of one group of episodes (normally one seed of one level and split).

    Returns:
        ``{"gsr", "ossr", "tsc"}``: GSR = successes / episodes, OSSR = one-shot successes / episodes (fractions in
        [0, 1]), TSC = mean ``steps_to_success`` over the successful episodes [high-level steps], NaN without any.

    Raises:
        ValueError: if ``records`` is empty.
    """
    if not records:
        raise ValueError("episode_metrics: no episodes")
    n = len(records)
    successes = [r.steps_to_success for r in records if r.success]
    one_shots = sum(1 for r in records if r.one_shot)
    return {
        "gsr": len(successes) / n,
        "ossr": one_shots / n,
        "tsc": float(np.mean(successes)) if successes else math.nan,
    }


def _mean_std(values: Iterable[float]) -> dict[str, float | None]:
    """Mean and population std (ddof=0) over the finite values; None for both when there are none."""
    finite = [v for v in values if not math.isnan(v)]
    if not finite:
        return {"mean": None, "std": None}
    arr = np.asarray(finite, dtype=np.float64)
    return {"mean": float(arr.mean()), "std": float(arr.std(ddof=0))}


def _summarize_cell(records: Sequence[EpisodeRecord]) -> dict:
    by_seed: dict[int, list[EpisodeRecord]] = {}
    for rec in records:
        by_seed.setdefault(int(rec.seed), []).append(rec)
    seeds = sorted(by_seed)
    per_seed = [episode_metrics(by_seed[s]) for s in seeds]
    categories = sorted({rec.category for rec in records})
    per_category = {}
    for cat in categories:
        values = []
        for s in seeds:
            in_cat = [r for r in by_seed[s] if r.category == cat]
            # A seed without episodes of this category has no GSR for it (NaN, skipped), not a GSR of 0.
            values.append(episode_metrics(in_cat)["gsr"] if in_cat else math.nan)
        per_category[cat] = _mean_std(values)
    n = len(records)
    k = sum(1 for r in records if r.success)
    return {
        "gsr_pooled": k / n,
        "gsr_se": math.sqrt(k / n * (1.0 - k / n) / n),
        "objects": len({r.object_id for r in records}),
        "gsr": _mean_std(m["gsr"] for m in per_seed),
        "ossr": _mean_std(m["ossr"] for m in per_seed),
        "tsc": _mean_std(m["tsc"] for m in per_seed),
        "episodes": n,
        "successes": sum(1 for r in records if r.success),
        "per_category": per_category,
        "outcomes": {name: sum(1 for r in records if getattr(r, name)) / n for name in OUTCOMES},
    }


def summarize(records: Iterable[EpisodeRecord]) -> dict:
    """Reduce episode records to the DQ-Bench summary.

    Metrics are computed per seed, then averaged over seeds (mean and population std, ddof=0); TSC averages only the
    seeds with at least one success, per-category GSR only the seeds with episodes of that category. Undefined values
    (TSC of a cell without any success) are ``None``, so the summary is plain JSON data.

    Returns:
        ``{"levels": {"<level>": {"<split>": cell}}, "seeds": [sorted seeds], "episode_count": total}``, levels in
        numeric order, splits in the order seen, unseen, all (``"all"`` pools both splits and is present only when
        a level has both). A cell is ``{"gsr_pooled": float, "gsr_se": float, "objects": int, "gsr": {"mean",
        "std"}, "ossr": {...}, "tsc": {...}, "episodes": int, "successes": int,
        "per_category": {category: {"mean", "std"}}, "outcomes": {"dropped", "fell_off", "robot_fell", "time_out"}}``
        with GSR/OSSR as fractions, TSC in high-level steps, outcomes as rates over the cell's episodes (all seeds);
        ``gsr_pooled`` is successes / episodes over all seeds, ``gsr_se`` its binomial standard error
        ``sqrt(p (1 - p) / n)``, ``objects`` the number of distinct objects in the cell.

    Raises:
        ValueError: if there are no records or one is not an :class:`EpisodeRecord`.
    """
    records = list(records)
    if not records:
        raise ValueError("summarize: no episode records")
    for i, rec in enumerate(records):
        if not isinstance(rec, EpisodeRecord):
            raise ValueError(f"summarize: episode {i} is a {type(rec).__name__}, not an EpisodeRecord")
    levels: dict[str, dict] = {}
    for level in sorted({int(r.level) for r in records}):
        at_level = [r for r in records if r.level == level]
        cells = {}
        for split in RECORD_SPLITS:
            in_split = [r for r in at_level if r.split == split]
            if in_split:
                cells[split] = _summarize_cell(in_split)
        if len(cells) == len(RECORD_SPLITS):
            cells["all"] = _summarize_cell(at_level)
        levels[str(level)] = cells
    return {"levels": levels, "seeds": sorted({int(r.seed) for r in records}), "episode_count": len(records)}


# --------------------------------------------------------------------------------------------------------- reports


def _splits_present(summaries: Mapping[str, dict]) -> list[str]:
    present = {split for s in summaries.values() for cells in s["levels"].values() for split in cells}
    return [split for split in _SPLIT_ORDER if split in present]


def _levels_present(summaries: Mapping[str, dict]) -> list[str]:
    return sorted({lv for s in summaries.values() for lv in s["levels"]}, key=int)


def _categories(summary: dict, split: str) -> list[str]:
    """Categories with episodes in ``split`` at any level, sorted."""
    return sorted({c for cells in summary["levels"].values() if split in cells for c in cells[split]["per_category"]})


def _fmt(stat: Mapping | None, scale: float, digits: int) -> str:
    """``"mean ± std"`` with a fixed number of decimals; ``"-"`` when undefined or absent."""
    if stat is None or stat.get("mean") is None:
        return "-"
    return f"{stat['mean'] * scale:.{digits}f} ± {stat['std'] * scale:.{digits}f}"


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]], align_first_left: bool = True) -> list[str]:
    sep = [":---" if (i == 0 and align_first_left) else "---:" for i in range(len(header))]
    return ["| " + " | ".join(header) + " |", "|" + "|".join(sep) + "|"] + ["| " + " | ".join(r) + " |" for r in rows]


def markdown_report(summaries: Mapping[str, dict], *, title: str, meta: Mapping | None = None) -> str:
    """The Markdown tables of one or more policies' summaries (rows = policies), laid out like the paper's tables.

    Per split: one table with the levels as column groups (GSR / OSSR / TSC each) and one row per policy; GSR and
    OSSR in percent with one decimal, TSC in high-level steps with two, all "mean ± std" over seeds. Then episode
    counts, per-category GSR and outcome rates.

    Args:
        summaries: policy name -> :func:`summarize` output, in row order.
        title: the document's heading.
        meta: printed under the heading (command, commit, date, ...), keys in the given order.
    """
    levels = _levels_present(summaries)
    splits = _splits_present(summaries)
    out = [f"# {title}", ""]
    for key, value in (meta or {}).items():
        out.append(f"- {key}: `{value}`" if key == "command" else f"- {key}: {value}")
    if meta:
        out.append("")
    for policy, s in summaries.items():
        seeds = ", ".join(str(x) for x in s["seeds"])
        out.append(f"{policy}: {s['episode_count']} episodes over {len(s['seeds'])} seeds ({seeds}).")
    out += [
        "",
        "Values are mean ± std over seeds (population std, ddof=0); each seed's value is computed from that seed's",
        "episodes. GSR and OSSR in %, TSC in high-level steps over successful episodes (mean over the seeds with at",
        'least one success); "-": undefined or not evaluated. Definitions: `docs/metrics.md`.',
        "",
    ]
    for split in splits:
        out += [f"## {_SPLIT_TITLES[split]}", ""]
        header = ["Method"] + [f"L{lv} {m}" for lv in levels for m in ("GSR (%)", "OSSR (%)", "TSC")]
        rows = []
        for policy, s in summaries.items():
            row = [policy]
            for lv in levels:
                cell = s["levels"].get(lv, {}).get(split)
                row += [
                    _fmt(cell and cell["gsr"], 100.0, 1),
                    _fmt(cell and cell["ossr"], 100.0, 1),
                    _fmt(cell and cell["tsc"], 1.0, 2),
                ]
            rows.append(row)
        out += _md_table(header, rows) + [""]
    out += [
        "## Episodes",
        "",
        "Episodes (successes) summed over seeds, objects in the cell, and the pooled GSR (%) with its binomial "
        "standard error.",
        "",
    ]
    header = ["Method", "Split"] + [f"Level {lv}" for lv in levels]
    rows = []
    for policy, s in summaries.items():
        for split in splits:
            row = [policy, split]
            for lv in levels:
                cell = s["levels"].get(lv, {}).get(split)
                row.append(
                    f"{cell['episodes']} ({cell['successes']}), {cell['objects']} obj, "
                    f"{100 * cell['gsr_pooled']:.1f} ± {100 * cell['gsr_se']:.1f}"
                    if cell
                    else "-"
                )
            rows.append(row)
    out += _md_table(header, rows) + [""]
    out += ["## GSR per category (%)", ""]
    for policy, s in summaries.items():
        for split in splits:
            cats = _categories(s, split)
            if not cats:
                continue
            out += [f"{policy}, {split}:", ""]
            rows = []
            for cat in cats:
                row = [cat]
                for lv in levels:
                    cell = s["levels"].get(lv, {}).get(split)
                    row.append(_fmt(cell["per_category"].get(cat) if cell else None, 100.0, 1))
                rows.append(row)
            out += _md_table(["Category"] + [f"Level {lv}" for lv in levels], rows) + [""]
    out += ["## Episode outcomes (% of episodes, all seeds)", ""]
    rows = []
    for policy, s in summaries.items():
        for lv in levels:
            for split in splits:
                cell = s["levels"].get(lv, {}).get(split)
                if cell:
                    rows.append([policy, lv, split] + [f"{100.0 * cell['outcomes'][o]:.1f}" for o in OUTCOMES])
    out += _md_table(["Method", "Level", "Split", *OUTCOMES], rows) + [""]
    return "\n".join(out)


def _csv_text(summary: dict) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["level", "split", "metric", "mean", "std", "episodes"])

    def num(x):
        return "" if x is None else repr(float(x))

    for lv, cells in summary["levels"].items():
        for split, cell in cells.items():
            n = cell["episodes"]
            for metric in ("gsr", "ossr", "tsc"):
                writer.writerow([lv, split, metric, num(cell[metric]["mean"]), num(cell[metric]["std"]), n])
            for cat, stat in cell["per_category"].items():
                writer.writerow([lv, split, f"gsr:{cat}", num(stat["mean"]), num(stat["std"]), n])
            for name in OUTCOMES:
                writer.writerow([lv, split, f"outcome:{name}", num(cell["outcomes"][name]), "", n])
    return buf.getvalue()


def _plot(summary: dict, out_dir: Path, title: str) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = _levels_present({"_": summary})
    splits = _splits_present({"_": summary})
    png_meta = {"Software": None}  # no version string: same inputs, same bytes
    paths = []

    def val(cell, metric, key):
        v = cell[metric][key] if cell else None
        return math.nan if v is None else v

    fig, axes = plt.subplots(1, len(splits), figsize=(4.5 * len(splits), 3.6), squeeze=False, sharey=True)
    x = np.arange(len(levels))
    for ax, split in zip(axes[0], splits, strict=True):
        cells = [summary["levels"][lv].get(split) for lv in levels]
        for k, (metric, label) in enumerate((("gsr", "GSR"), ("ossr", "OSSR"))):
            means = [100 * val(c, metric, "mean") for c in cells]
            stds = [100 * val(c, metric, "std") for c in cells]
            ax.bar(x + (k - 0.5) * 0.38, means, 0.38, yerr=stds, capsize=3, label=label)
        ax.set_xticks(x, [f"L{lv}" for lv in levels])
        ax.set_ylim(0, 122)  # room for the legend above 100 %
        ax.set_yticks(range(0, 101, 20))
        ax.set_title(split)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("% of episodes (mean ± std over seeds)")
    axes[0][0].legend(loc="upper center", ncol=2)
    fig.suptitle(title)
    fig.tight_layout()
    paths.append(out_dir / "gsr_ossr.png")
    fig.savefig(paths[-1], dpi=100, metadata=png_meta)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(4.5, 3.6))
    width = 0.8 / len(splits)
    for k, split in enumerate(splits):
        cells = [summary["levels"][lv].get(split) for lv in levels]
        ax.bar(
            x + (k - (len(splits) - 1) / 2) * width,
            [val(c, "tsc", "mean") for c in cells],
            width,
            yerr=[val(c, "tsc", "std") for c in cells],
            capsize=3,
            label=split,
        )
    ax.set_xticks(x, [f"L{lv}" for lv in levels])
    ax.set_ylabel("TSC [high-level steps]")
    ax.set_ylim(0, ax.get_ylim()[1] * 1.25)  # room for the legend above the bars
    ax.legend(loc="upper center", ncol=len(splits))
    ax.grid(axis="y", alpha=0.3)
    ax.set_title(title)
    fig.tight_layout()
    paths.append(out_dir / "tsc.png")
    fig.savefig(paths[-1], dpi=100, metadata=png_meta)
    plt.close(fig)

    cat_splits = [sp for sp in splits if sp != "all"] or splits
    fig, axes = plt.subplots(
        1,
        len(cat_splits),
        figsize=(len(cat_splits) * (0.8 * len(levels) + 2.4) + 1.0, 3.8),
        squeeze=False,
        layout="constrained",
    )
    for ax, split in zip(axes[0], cat_splits, strict=True):
        cats = _categories(summary, split)
        grid = np.full((len(cats), len(levels)), np.nan)
        for j, lv in enumerate(levels):
            cell = summary["levels"][lv].get(split)
            for i, cat in enumerate(cats):
                stat = cell["per_category"].get(cat) if cell else None
                if stat and stat["mean"] is not None:
                    grid[i, j] = 100 * stat["mean"]
        image = ax.imshow(grid, vmin=0, vmax=100, cmap="viridis", aspect="auto")
        for (i, j), v in np.ndenumerate(grid):
            if not math.isnan(v):
                ax.text(j, i, f"{v:.0f}", ha="center", va="center", color="w" if v < 60 else "k", fontsize=8)
        ax.set_xticks(range(len(levels)), [f"L{lv}" for lv in levels])
        ax.set_yticks(range(len(cats)), cats)
        ax.set_title(f"GSR (%) per category, {split}")
    fig.colorbar(image, ax=axes[0].tolist(), shrink=0.8)
    paths.append(out_dir / "category_gsr.png")
    fig.savefig(paths[-1], dpi=100, metadata=png_meta)
    plt.close(fig)
    return paths


def write_reports(
    summary: dict, out_dir: str | Path, *, title: str, meta: Mapping, records: Sequence[EpisodeRecord] | None = None
) -> dict[str, Path]:
    """Write ``results.json``, ``results.md``, ``results.csv`` and the plots of one policy's summary.

    * ``results.json``: ``{"title", "meta", "levels", "seeds", "episode_count", "episodes"}`` (the summary plus
      title and meta, and ``episodes``: the records the table was computed from, one dict per episode with the
      fields of :data:`RECORD_FIELDS`, or ``[]`` without ``records``), valid JSON (undefined values are ``null``).
    * ``episodes.csv`` (with ``records``): the same records, one row each, columns :data:`RECORD_FIELDS`.
    * ``results.md``: :func:`markdown_report` with ``meta["policy"]`` as the table row.
    * ``results.csv``: long format, columns ``level, split, metric, mean, std, episodes``; per (level, split) the rows
      ``gsr``, ``ossr``, ``tsc``, ``gsr:<category>`` per category and ``outcome:<name>`` per outcome (std empty);
      fractions, not percent; empty cells for undefined values.
    * ``gsr_ossr.png`` (bars per level with std error bars, a panel per split), ``tsc.png``, ``category_gsr.png``
      (heatmap category x level, a panel per object split).

    Args:
        summary: :func:`summarize` output.
        out_dir: created if missing; existing files of the same names are replaced.
        title: report title (Markdown heading, plot titles).
        meta: must contain ``command``, ``commit``, ``policy``, ``date``; further keys are kept in the JSON and the
            Markdown.
        records: the episodes ``summary`` was computed from (``summarize(records)``), written beside it.

    Returns:
        ``{"json", "md", "csv", "gsr_ossr", "tsc", "category_gsr"}`` (and ``"episodes_csv"``) -> paths written.

    Raises:
        ValueError: if ``meta`` lacks a required key or ``summary`` lacks the summary's keys.
    """
    missing = [key for key in REQUIRED_META if key not in meta]
    if missing:
        raise ValueError(f"write_reports: meta lacks {missing} (needs {list(REQUIRED_META)})")
    missing = [key for key in ("levels", "seeds", "episode_count") if key not in summary]
    if missing:
        raise ValueError(f"write_reports: summary lacks {missing}; pass the output of summarize()")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = dict(meta)
    paths = {"json": out_dir / "results.json", "md": out_dir / "results.md", "csv": out_dir / "results.csv"}
    rows = [_record_row(r) for r in records or ()]
    payload = {"title": title, "meta": meta, **{k: summary[k] for k in ("levels", "seeds", "episode_count")}}
    payload["episodes"] = rows
    if records is not None:
        paths["episodes_csv"] = out_dir / "episodes.csv"
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=RECORD_FIELDS, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
        paths["episodes_csv"].write_text(buf.getvalue())
    paths["json"].write_text(json.dumps(payload, indent=1, allow_nan=False, default=str) + "\n")
    paths["md"].write_text(markdown_report({str(meta["policy"]): summary}, title=title, meta=meta))
    paths["csv"].write_text(_csv_text(summary))
    for path in _plot(summary, out_dir, title):
        paths[path.stem] = path
    return paths

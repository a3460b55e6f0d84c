"""Argument checks shared by the command-line tools, in the standard library only: they run before Warp, Newton or
torch is imported, so that a bad argument is refused in well under a second, before any start-up.

Every expected failure of a CLI is one line on stderr, ``dqwarp.<cli>: error: <message>``, and exit status 2 (the
status of argparse's own refusals): :class:`ArgumentParser` does that for the parser's errors, :func:`cli_main` for
a :class:`UsageError` (or a ``SystemExit`` that carries a message) raised while the command checks its arguments
and starts.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

__all__ = [
    "ArgumentParser",
    "HelpFormatter",
    "UsageError",
    "at_least",
    "checked_physics",
    "checkpoint_file",
    "cli_main",
    "cuda_device_count",
    "device_name",
    "empty_folder",
    "fail",
    "json_file",
    "object_ids",
    "require_device",
    "warn",
]


class UsageError(Exception):
    """An expected failure of a command (a bad argument, a missing or unreadable file): reported as one line."""


def _one_line(message: str) -> str:
    return " ".join(str(message).split("\n")).strip()


def fail(cli: str, message: str):
    """Print ``dqwarp.<cli>: error: <message>`` (newlines folded) on stderr and exit with status 2.

    Raises:
        SystemExit: always, with code 2.
    """
    print(f"dqwarp.{cli}: error: {_one_line(message)}", file=sys.stderr, flush=True)
    raise SystemExit(2)


def warn(cli: str, message: str) -> None:
    """Print ``dqwarp.<cli>: warning: <message>`` (one line) on stderr."""
    print(f"dqwarp.{cli}: warning: {_one_line(message)}", file=sys.stderr, flush=True)


def cli_main(cli: str):
    """Decorator of a CLI's ``main``: a :class:`UsageError`, or a ``SystemExit`` whose code is a message, becomes
    :func:`fail`'s one line and exit status 2 (no traceback); any other exception passes through."""

    def wrap(main):
        @functools.wraps(main)
        def run(*args, **kwargs):
            try:
                return main(*args, **kwargs)
            except UsageError as e:
                fail(cli, str(e))
            except SystemExit as e:
                if isinstance(e.code, str):
                    fail(cli, e.code)
                raise

        return run

    return wrap


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default in its help, except ``None`` and ``False`` (an unset value or an off switch, which
    the help text itself explains, e.g. "default: smoke, or the resumed run's")."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` of ``python -m dqwarp.<cli>`` whose refusals are :func:`fail`'s one line.

    Args:
        cli: The command's name after ``dqwarp.``, e.g. ``"train"``.
        **kwargs: Passed on to argparse (``formatter_class`` defaults to :class:`HelpFormatter`; the
            ``description`` loses its reST double backquotes).
    """

    def __init__(self, cli: str, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        if kwargs.get("description"):  # module docstrings are reST: no ``literal`` quotes in the terminal
            kwargs["description"] = kwargs["description"].replace("``", "")
        super().__init__(prog=f"python -m dqwarp.{cli}", **kwargs)
        self.cli = cli

    def error(self, message: str):
        """One line ``dqwarp.<cli>: error: <message>`` and exit status 2 (argparse prints the usage first)."""
        fail(self.cli, message)


def at_least(minimum: float, kind: type = int):
    """An argparse ``type`` that reads a ``kind`` number and refuses one below ``minimum``.

    Example:
        ``parser.add_argument("--num-envs", type=at_least(1))`` refuses ``--num-envs 0`` with
        "argument --num-envs: must be an integer >= 1, got '0'".
    """
    what = "an integer" if kind is int else "a number"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what} >= {minimum:g}, got {text!r}") from None
        if not value >= minimum:  # also refuses a float NaN
            raise argparse.ArgumentTypeError(f"must be {what} >= {minimum:g}, got {text!r}")
        return value

    return parse


def device_name(text: str) -> str:
    """An argparse ``type`` for ``--device``: ``cpu``, ``cuda`` or ``cuda:N`` (whether it exists is
    :func:`require_device`'s question)."""
    index = text[5:] if text.startswith("cuda:") else "0"
    if text not in ("cpu", "cuda") and not (text.startswith("cuda:") and index.isdigit()):
        raise argparse.ArgumentTypeError(f"unknown device {text!r}: valid are 'cpu', 'cuda' or 'cuda:N'")
    return text


def cuda_device_count() -> int:
    """CUDA devices that the NVIDIA driver reports (0 without a driver), asked of the driver library directly
    (``cuInit`` and ``cuDeviceGetCount`` through ctypes: no Warp or torch start-up)."""
    import ctypes

    names = ("nvcuda.dll",) if sys.platform == "win32" else ("libcuda.so.1", "libcuda.so")
    for name in names:
        try:
            lib = ctypes.CDLL(name)
        except OSError:
            continue
        count = ctypes.c_int(0)
        if lib.cuInit(0) != 0 or lib.cuDeviceGetCount(ctypes.byref(count)) != 0:
            return 0
        return count.value
    return 0


def require_device(device: str, flag: str = "--device") -> None:
    """Refuse a CUDA device that this machine does not have.

    Raises:
        UsageError: naming the devices there are.
    """
    if not device.startswith("cuda"):
        return
    index = int(device[5:]) if device.startswith("cuda:") else 0
    count = cuda_device_count()
    if count == 0:
        raise UsageError(
            f"{flag} {device}: this machine has no CUDA device (no NVIDIA driver or GPU); use --device cpu"
        )
    if index >= count:
        raise UsageError(f"{flag} {device}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")


def checked_physics(physics: str | None, device: str = "cpu") -> str:
    """:func:`dqwarp.physics.resolve_physics` (the backend given, or the device's default), refused as a
    :class:`UsageError` (e.g. ``--physics mujoco_c --device cuda``)."""
    from dqwarp.physics import resolve_physics

    try:
        return resolve_physics(physics, device)
    except ValueError as e:
        raise UsageError(str(e)) from None


def checkpoint_file(path: Path, flag: str = "--checkpoint") -> Path:
    """``path`` if it is a complete PyTorch checkpoint (:func:`dqwarp.run_folder.checkpoint_problem`).

    Raises:
        UsageError: naming the file and what is wrong with it (missing, empty, truncated, not a checkpoint).
    """
    from dqwarp.run_folder import checkpoint_problem

    problem = checkpoint_problem(Path(path))
    if problem is not None:
        raise UsageError(f"{flag} {path}: {problem}")
    return Path(path)


def json_file(path: Path, what: str = "") -> dict:
    """The JSON object in ``path``.

    Args:
        path: The file.
        what: Said after the file name in the error, e.g. "the run's config".

    Raises:
        UsageError: naming the file when it cannot be read or is not a JSON object (e.g. half written).
    """
    label = f"{path} ({what})" if what else str(path)
    try:
        data = json.loads(Path(path).read_text())
    except OSError as e:
        raise UsageError(f"cannot read {label}: {e.strerror}") from None
    except UnicodeDecodeError:
        raise UsageError(f"{label} is not a text file") from None
    except json.JSONDecodeError as e:
        raise UsageError(
            f"{label} is not valid JSON ({e.msg} at line {e.lineno} column {e.colno}): a half-written or edited file?"
        ) from None
    if not isinstance(data, dict):
        raise UsageError(f"{label} holds a JSON {type(data).__name__}, not an object")
    return data


def empty_folder(path: Path, flag: str = "--out", overwrite: bool = False) -> Path:
    """``path`` if it is an output folder the command may write into: absent, empty, or any folder with
    ``overwrite``.

    Raises:
        UsageError: for a file, or a folder that holds files without ``overwrite`` (the message names a few).
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{flag} {path} is a file, not a folder")
    if path.is_dir() and not overwrite:
        names = sorted(p.name for p in path.iterdir())
        if names:
            shown = ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")
            raise UsageError(f"{flag} {path} already holds {shown}: pass --overwrite to replace, or another folder")
    return path


def object_ids(ids, flag: str = "--objects") -> tuple[str, ...]:
    """``ids`` if each is a YCB id of the object manifest (:func:`dqwarp.objects.get_object`).

    Raises:
        UsageError: for an unknown id, listing the valid ones.
    """
    from dqwarp.objects import get_object

    try:
        return tuple(get_object(i).ycb_id for i in ids)
    except KeyError as e:
        raise UsageError(f"{flag}: {e.args[0]}") from None

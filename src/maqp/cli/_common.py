"""Helpers shared by the CLI modules: error reporting, warnings, output folders and JSON output.

Conventions: an error is one line ``error: ...`` on stderr and exit code 2 for bad input (arguments, files, data), 1
when a file system operation failed (an unwritable or full output folder: :func:`fail_os`); a warning is one line
``warning: ...`` on stderr (:func:`one_line_warnings`).
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import sys
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NoReturn, TypeVar

import typer

from maqp.errors import MaqpError  # noqa: F401  (re-exported for CLI modules)


def fail(message: str, code: int = 2) -> NoReturn:
    """Print ``message`` on stderr and exit with ``code``."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def os_error_message(e: OSError) -> str:
    """One line for an OSError, naming the path: ``/ro/out/frames: Permission denied``."""
    reason = e.strerror or str(e) or type(e).__name__
    if e.filename is None:
        return reason
    other = f" -> {os.fsdecode(e.filename2)}" if getattr(e, "filename2", None) else ""
    return f"{os.fsdecode(e.filename)}{other}: {reason}"


def fail_os(e: OSError) -> NoReturn:
    """:func:`fail` with :func:`os_error_message` and exit code 1 (a file or folder could not be used, e.g. an
    unwritable or full output folder)."""
    fail(os_error_message(e), code=1)


_MAQP_DIR = str(Path(__file__).resolve().parents[1])


def _ours(category: type[Warning], filename: str) -> bool:
    return getattr(category, "__module__", "").startswith("maqp") or os.path.abspath(filename).startswith(_MAQP_DIR)


def _module_of(filename: str) -> str:
    """The top-level package a warning came from (``torch``, ``numpy``, ...), from its file name."""
    parts = Path(filename).parts
    if "site-packages" in parts:
        i = parts.index("site-packages")
        if i + 1 < len(parts):
            return Path(parts[i + 1]).stem
    return Path(filename).stem


@contextmanager
def one_line_warnings() -> Iterator[None]:
    """Print warnings as one line ``warning: MESSAGE`` on stderr, once per message: maqp's own (its warning
    classes, or issued from its code) as they are, other libraries' with ``(Category from package)`` appended;
    with ``maqp -v`` (``MAQP_VERBOSE``) other libraries' keep Python's format (file, line, source line)."""
    seen: set[str] = set()
    with warnings.catch_warnings():
        previous = warnings.showwarning

        def show(message: Any, category: type[Warning], filename: str, lineno: int, file: Any = None,
                 line: str | None = None) -> None:
            text = " ".join(str(message).split())
            if not _ours(category, filename):
                if os.environ.get("MAQP_VERBOSE"):  # maqp -v: the library's own format (file, line, source)
                    previous(message, category, filename, lineno, file, line)
                    return
                text = f"{text} ({category.__name__} from {_module_of(filename)})"
            if text not in seen:
                seen.add(text)
                typer.echo(f"warning: {text}", err=True)

        warnings.showwarning = show
        yield


F = TypeVar("F", bound=Callable[..., Any])


def with_one_line_warnings(fn: F) -> F:
    """Decorator form of :func:`one_line_warnings` for a typer command (the signature is kept)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with one_line_warnings():
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def check_output_dir(out: Path, option: str, overwrite: bool, what: str) -> None:
    """The read-only part of :func:`prepare_output_dir`: refuse a non-folder, or a non-empty folder without
    ``overwrite`` (:class:`MaqpError` naming a few of its entries)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise MaqpError(f"{option} {out}: exists and is not a folder")
    if out.is_dir() and not overwrite:
        entries = sorted(out.iterdir())
        if entries:
            names = ", ".join(p.name + ("/" if p.is_dir() else "") for p in entries[:4])
            more = f" and {len(entries) - 4} more" if len(entries) > 4 else ""
            raise MaqpError(f"{option} {out} is not empty ({names}{more}); pass --overwrite to replace {what} there "
                            f"(only its files are removed), or choose another folder")


def prepare_output_dir(out: Path, option: str, overwrite: bool, is_ours: Callable[[Path], bool],
                       what: str) -> list[Path]:
    """Make ``out`` ready for a command's output and return the entries removed.

    A folder that exists and is not empty is refused (:class:`MaqpError`, naming a few of its entries) unless
    ``overwrite``; then the entries ``is_ours(path)`` selects (the files this command writes) are removed first, and
    anything else is kept. A path that exists and is not a folder is refused. OSError (not writable) propagates.
    """
    out = Path(out)
    check_output_dir(out, option, overwrite, what)
    removed: list[Path] = []
    if out.is_dir() and overwrite:
        for p in sorted(out.iterdir()):
            if is_ours(p):
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p)
                else:
                    p.unlink()
                removed.append(p)
    out.mkdir(parents=True, exist_ok=True)
    return removed


def print_json(obj: Any) -> None:
    """Print one JSON object on stdout (numpy scalars and arrays are converted)."""
    import numpy as np

    def default(o: Any) -> Any:
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        if hasattr(o, "__fspath__"):
            return str(o)
        raise TypeError(f"not JSON serialisable: {type(o)!r}")

    sys.stdout.write(json.dumps(obj, default=default) + "\n")
    sys.stdout.flush()


def parse_kv(items: list[str] | None, name: str = "--data-opt") -> dict[str, Any]:
    """``["num_scenes=200", "clutter=true", "tag=a"]`` → ``{"num_scenes": 200, "clutter": True, "tag": "a"}``: the
    repeatable ``KEY=VALUE`` options of every command (a value that parses as JSON is decoded, else kept as text);
    MaqpError naming the option ``name`` for an item without ``=``."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise MaqpError(f"{name} expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out

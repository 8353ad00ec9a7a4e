"""Progress on stderr for the long steps of every command: :class:`Progress` (issue 19).

Three modes, picked once per command:

* ``"rich"`` (stderr is a terminal): a live rich display, one bar per phase (``train``, ``validation``, ``final
  evaluation``, ...), redrawn several times a second, so a long phase never looks frozen;
* ``"lines"`` (stderr is a file or a pipe, e.g. a CI log): one line when a phase starts (with its size), a line at
  most every ``every_s`` seconds while it runs, and one when it ends;
* ``"off"`` (``--no-progress``, ``--json``, ``--quiet``): nothing.

Log lines (:meth:`Progress.log`) go above a live bar in ``rich`` mode and to stderr otherwise (also in ``off`` mode
unless ``quiet``). Nothing is ever written to stdout: ``--json`` output stays one parseable object.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any, TextIO

__all__ = ["Progress", "progress_mode", "phase_callback"]


def progress_mode(enabled: bool, stream: TextIO | None = None) -> str:
    """``"rich"`` when ``enabled`` and ``stream`` (stderr) is a terminal, ``"lines"`` when enabled otherwise,
    ``"off"`` when not enabled."""
    if not enabled:
        return "off"
    stream = sys.stderr if stream is None else stream
    try:
        tty = stream.isatty()
    except (AttributeError, ValueError):
        tty = False
    return "rich" if tty else "lines"


def _fmt_s(s: float) -> str:
    s = max(0.0, float(s))
    if s < 60:
        return f"{s:.0f}s"
    m, s = divmod(int(s + 0.5), 60)
    if m < 60:
        return f"{m}m{s:02d}s"
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m"


class Progress:
    """Phase progress on stderr (module docstring). Use as a context manager, or call :meth:`close`.

    ``start(name, total, done=0, info='')`` begins (or restarts) phase ``name``; ``update(name, done, info=None)``
    moves it; ``finish(name, info='')`` ends it; ``log(line)`` prints a line. ``total`` may be None (unknown size).
    """

    def __init__(self, enabled: bool = True, mode: str | None = None, every_s: float = 30.0,
                 stream: TextIO | None = None, quiet: bool = False) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.mode = mode or progress_mode(enabled, self.stream)
        self.every_s = float(every_s)
        self.quiet = quiet
        self._phases: dict[str, dict[str, Any]] = {}
        self._rich: Any = None
        if self.mode == "rich":
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn, \
                TimeElapsedColumn, TimeRemainingColumn

            self._rich = RichProgress(
                TextColumn("{task.description}", markup=False), BarColumn(), MofNCompleteColumn(),
                TextColumn("{task.fields[info]}", markup=False), TimeElapsedColumn(), TimeRemainingColumn(),
                console=Console(file=self.stream, stderr=self.stream is sys.stderr), transient=False,
                refresh_per_second=4,
            )
            self._rich.start()

    @classmethod
    def for_cli(cls, progress: bool = True, as_json: bool = False, **kw: Any) -> "Progress":
        """The display of a command: off with ``--no-progress``; with ``--json`` only the live bar on a terminal
        (stderr; stdout keeps the one JSON object), no lines in a log file; otherwise :func:`progress_mode`."""
        mode = progress_mode(progress, kw.get("stream"))
        if as_json and mode == "lines":
            mode = "off"
        return cls(mode=mode, **kw)

    # -- context manager ---------------------------------------------------------------------------------------
    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def active(self) -> bool:
        return self.mode != "off"

    def _line(self, text: str) -> None:
        if self._rich is not None:
            self._rich.console.print(text, markup=False, highlight=False)
        else:
            print(text, file=self.stream, flush=True)

    def log(self, line: str) -> None:
        """A log line (above the bar; on stderr without one; dropped when ``quiet``)."""
        if not self.quiet:
            self._line(line)

    def start(self, name: str, total: int | None, done: int = 0, info: str = "") -> None:
        ph = self._phases.get(name)
        now = time.monotonic()
        if self._rich is not None:
            if ph is None:
                task = self._rich.add_task(name, total=total, completed=done, info=info)
            else:
                task = ph["task"]
                self._rich.reset(task, start=True, total=total, completed=done, info=info, visible=True)
            self._phases[name] = {"task": task, "t0": now, "last": now, "total": total, "done": done}
            return
        self._phases[name] = {"task": None, "t0": now, "last": now, "total": total, "done": done}
        if self.mode == "lines":
            size = "" if total is None else f" ({done}/{total})"
            self._line(f"{name}: started{size}" + (f", {info}" if info else ""))

    def update(self, name: str, done: int, info: str | None = None, total: int | None = None) -> None:
        ph = self._phases.get(name)
        if ph is None:
            self.start(name, total, done, info or "")
            return
        ph["done"] = done
        if total is not None:
            ph["total"] = total
        if self._rich is not None:
            kw: dict[str, Any] = {"completed": done}
            if info is not None:
                kw["info"] = info
            if total is not None:
                kw["total"] = total
            self._rich.update(ph["task"], **kw)
            return
        if self.mode == "lines":
            now = time.monotonic()
            if now - ph["last"] >= self.every_s:
                ph["last"] = now
                self._line(self._status(name, ph, info))

    def _status(self, name: str, ph: dict[str, Any], info: str | None) -> str:
        el = time.monotonic() - ph["t0"]
        tot, done = ph["total"], ph["done"]
        if tot:
            eta = el / done * (tot - done) if done else None
            s = f"{name}: {done}/{tot} ({100 * done / tot:.0f} %), {_fmt_s(el)}" + \
                ("" if eta is None else f", about {_fmt_s(eta)} left")
        else:
            s = f"{name}: {done}, {_fmt_s(el)}"
        return s + (f", {info}" if info else "")

    def finish(self, name: str, info: str = "") -> None:
        ph = self._phases.get(name)
        if ph is None or ph.get("finished"):
            return
        ph["finished"] = True
        if self._rich is not None:
            kw: dict[str, Any] = {} if not info else {"info": info}
            if ph["total"] is None:  # an unsized phase: show it as one finished unit (stops its clock)
                ph["total"] = kw["total"] = max(1, ph["done"])
            kw["completed"] = ph["done"] = ph["total"]
            self._rich.update(ph["task"], **kw)
            self._rich.stop_task(ph["task"])
            return
        if self.mode == "lines":
            el = time.monotonic() - ph["t0"]
            size = "" if ph["total"] is None else f" {ph['done']}/{ph['total']}"
            self._line(f"{name}: done{size} in {_fmt_s(el)}" + (f", {info}" if info else ""))

    def callback(self, name: str, total: int | None, info: str = "") -> Callable[[int], None]:
        """``cb(done)`` for a library loop: starts phase ``name`` now and finishes it when ``done == total``."""
        self.start(name, total, 0, info)

        def cb(done: int) -> None:
            self.update(name, done)
            if total is not None and done >= total:
                self.finish(name)

        return cb

    def close(self) -> None:
        if self._rich is not None:
            self._rich.stop()
            self._rich = None


def phase_callback(progress: "Progress | None") -> Callable[[str, int, int | None], None]:
    """``cb(phase, done, total)`` (the form ``run_safety_eval`` / ``demo`` call) driving ``progress``."""

    def cb(phase: str, done: int, total: int | None) -> None:
        if progress is None:
            return
        if phase not in progress._phases:
            progress.start(phase, total, done)
        else:
            progress.update(phase, done, total=total)
        if total is not None and done >= total:
            progress.finish(phase)

    return cb

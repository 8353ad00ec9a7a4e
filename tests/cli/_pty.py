"""Run a ``maqp`` command on a pseudo-terminal (stdin/stdout/stderr a pty, as in a person's shell) and record when
each chunk of output arrived (issue 19's progress and Ctrl-C tests)."""

from __future__ import annotations

import os
import re
import select
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field

_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b\][^\x07]*\x07|\r")


@dataclass
class PtyRun:
    rc: int | None
    chunks: list[tuple[float, str]] = field(default_factory=list)  # (seconds since start, text)

    @property
    def text(self) -> str:
        return _ANSI.sub("\n", "".join(t for _, t in self.chunks))

    def gaps(self, after_s: float = 0.0) -> tuple[float, float]:
        """(first output time, largest gap between outputs) over the run."""
        times = [t for t, _ in self.chunks if t >= after_s]
        if not times:
            return float("inf"), float("inf")
        gaps = [b - a for a, b in zip(times, times[1:])]
        return times[0], max(gaps, default=0.0)


def run_on_pty(args: list[str], timeout_s: float = 120.0, sigint_when: str | None = None,
               env: dict[str, str] | None = None, cwd: str | None = None, sigint_delay_s: float = 0.0) -> PtyRun:
    """Run ``python -m maqp.cli.main ARGS`` on a pty; with ``sigint_when`` send SIGINT once that text (regex) has
    appeared (after ``sigint_delay_s``). Returns the exit code and the timed output chunks."""
    master, slave = os.openpty()
    full_env = {**os.environ, "COLUMNS": "120", "LINES": "40", "TERM": "xterm", "OMP_NUM_THREADS": "1",
                "PYTHONUNBUFFERED": "1", **(env or {})}
    full_env.pop("NO_COLOR", None)
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "maqp.cli.main", *args], stdin=slave, stdout=slave, stderr=slave,
                            env=full_env, cwd=cwd, close_fds=True, start_new_session=True)
    os.close(slave)
    res = PtyRun(rc=None)
    buf = ""
    sent_at: float | None = None
    try:
        while True:
            now = time.monotonic() - t0
            if now > timeout_s:
                os.killpg(proc.pid, signal.SIGKILL)
                break
            r, _, _ = select.select([master], [], [], 0.2)
            if r:
                try:
                    data = os.read(master, 65536)
                except OSError:  # EIO: the child closed the pty
                    data = b""
                if not data:
                    if proc.poll() is not None:
                        break
                    continue
                text = data.decode("utf-8", "replace")
                res.chunks.append((time.monotonic() - t0, text))
                buf += _ANSI.sub("\n", text)
            elif proc.poll() is not None:
                break
            if sigint_when and sent_at is None and re.search(sigint_when, buf):
                sent_at = time.monotonic()
            if sent_at is not None and sigint_when and time.monotonic() - sent_at >= sigint_delay_s:
                proc.send_signal(signal.SIGINT)
                sigint_when = None
    finally:
        os.close(master)
        res.rc = proc.wait(timeout=30)
    return res

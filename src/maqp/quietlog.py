"""Third-party native log output kept off the user's terminal unless asked for (issue 19).

mediapipe's C++ side (TensorFlow Lite, absl, glog) writes ``INFO: Created TensorFlow Lite XNNPACK delegate``,
``WARNING: All log messages before absl::InitializeLog() ...`` and ``W0000 ... inference_feedback_manager.cc``
straight to file descriptor 2 when its graph is built and first run, whatever ``TF_CPP_MIN_LOG_LEVEL`` /
``GLOG_minloglevel`` say. :func:`native_stderr_quiet` sends fd 2 to a temporary file for such a block and drops it,
unless the block fails (then it is shown, to explain the failure); with ``maqp -v`` (``MAQP_VERBOSE``) nothing is
captured.
"""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["native_stderr_quiet"]


@contextmanager
def native_stderr_quiet(enabled: bool | None = None) -> Iterator[None]:
    """Capture (and drop) what is written to fd 2 during the block; shown when the block raises.

    ``enabled`` None: quiet unless ``MAQP_VERBOSE`` is set (``maqp -v``).
    """
    if enabled is None:
        enabled = not os.environ.get("MAQP_VERBOSE")
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, ValueError, OSError):  # no real stderr (e.g. captured by a test runner)
        fd = None
    if not enabled or fd is None:
        yield
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), fd)
        failed = True
        try:
            yield
            failed = False
        finally:
            try:
                sys.stderr.flush()
            except (OSError, ValueError):
                pass
            os.dup2(saved, fd)
            os.close(saved)
            if failed:  # the native lines may say why
                tmp.seek(0)
                sys.stderr.write(tmp.read().decode("utf-8", "replace"))
                sys.stderr.flush()

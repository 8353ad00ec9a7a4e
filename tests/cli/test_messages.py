"""Warnings as one readable line through the CLI's own messages; third-party C++ loggers quiet unless ``-v``
(issue 19)."""

from __future__ import annotations

import os
import warnings

from maqp.cli._common import one_line_warnings
from maqp.cli.main import QUIET_LOG_ENV, quiet_third_party_logs


def test_a_third_party_warning_is_one_line_naming_its_package(capsys, monkeypatch):
    import maqp.cli._common as common

    maqp_file = common.__file__
    monkeypatch.delenv("MAQP_VERBOSE", raising=False)
    with one_line_warnings():
        for _ in range(2):  # once per message
            warnings.warn_explicit("something\n  changed", FutureWarning,
                                   "/x/lib/python3.11/site-packages/torch/nn/modules/module.py", 12)
        warnings.warn_explicit("maqp's own", UserWarning, maqp_file, 5)
    err = capsys.readouterr().err.splitlines()
    assert err == ["warning: something changed (FutureWarning from torch)", "warning: maqp's own"], err


def test_verbose_keeps_the_library_format(capsys, monkeypatch):
    monkeypatch.setenv("MAQP_VERBOSE", "1")
    seen = []
    monkeypatch.setattr(warnings, "showwarning", lambda *a, **k: seen.append(warnings.formatwarning(*a[:4])))
    with one_line_warnings():
        warnings.warn_explicit("deprecated", DeprecationWarning, "/x/site-packages/numpy/core.py", 3)
    assert capsys.readouterr().err == ""
    assert len(seen) == 1 and "core.py:3: DeprecationWarning: deprecated" in seen[0]


def test_third_party_loggers_are_quiet_by_default_and_verbose_leaves_them(monkeypatch):
    for k in QUIET_LOG_ENV:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("GLOG_minloglevel", "0")  # a user's own setting wins
    quiet_third_party_logs(False)
    assert os.environ["TF_CPP_MIN_LOG_LEVEL"] == "3" and os.environ["GLOG_minloglevel"] == "0"
    for k in QUIET_LOG_ENV:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.delenv("MAQP_VERBOSE", raising=False)
    quiet_third_party_logs(True)
    assert "TF_CPP_MIN_LOG_LEVEL" not in os.environ and os.environ["MAQP_VERBOSE"] == "1"
    monkeypatch.delenv("MAQP_VERBOSE")


def test_native_stderr_is_dropped_unless_verbose_or_failing(tmp_path):
    import subprocess
    import sys

    code = ("import os, sys\nfrom maqp.quietlog import native_stderr_quiet\n"
            "with native_stderr_quiet():\n    os.write(2, b'INFO: native spam\\n')\n"
            "print('after', file=sys.stderr)\n"
            "try:\n    with native_stderr_quiet():\n        os.write(2, b'why it failed\\n')\n"
            "        raise RuntimeError('x')\nexcept RuntimeError:\n    pass\n")
    env = {k: v for k, v in os.environ.items() if k != "MAQP_VERBOSE"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert r.stderr == "after\nwhy it failed\n", r.stderr
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env={**env, "MAQP_VERBOSE": "1"})
    assert r.stderr.startswith("INFO: native spam\nafter\n"), r.stderr

"""Entry point of the ``maqp`` command line."""

from __future__ import annotations

import importlib
import os
import pkgutil

import typer

import maqp


#: environment variables that silence the C++ loggers of TensorFlow Lite / mediapipe (glog, absl) when they load
QUIET_LOG_ENV = {"TF_CPP_MIN_LOG_LEVEL": "3", "GLOG_minloglevel": "2", "ABSL_MIN_LOG_LEVEL": "2"}


def quiet_third_party_logs(verbose: bool = False) -> None:
    """No third-party log spam by default: set :data:`QUIET_LOG_ENV` (unless the user set them; also inherited by
    worker processes) and the ``absl`` / ``tensorflow`` Python loggers to errors. ``verbose`` (``maqp -v``) leaves
    everything as the libraries set it."""
    import logging

    if verbose:
        os.environ["MAQP_VERBOSE"] = "1"
        return
    for k, v in QUIET_LOG_ENV.items():
        os.environ.setdefault(k, v)
    for name in ("absl", "tensorflow", "mediapipe"):
        logging.getLogger(name).setLevel(logging.ERROR)


def _stop_cleanly_on_ctrl_c(ctx: typer.Context) -> None:
    """Ctrl-C outside a checkpointing loop: one line saying what stopped and exit 130 (not click's "Aborted!",
    exit 1). ``maqp train`` / ``maqp patch train`` replace this handler while they train (they save and say how to
    resume, :mod:`maqp.interrupt`); the previous handler is back when the command returns."""
    import signal
    import sys
    import threading

    if threading.current_thread() is not threading.main_thread():
        return
    words = [a for a in sys.argv[1:] if not a.startswith("-")][:2]
    what = "maqp " + " ".join(words) if words else "maqp"

    def handler(signum: int, frame: object) -> None:
        signal.signal(signal.SIGINT, signal.default_int_handler)  # a second Ctrl-C: Python's own
        sys.stderr.write(f"\ninterrupted: {what} stopped (Ctrl-C) before it finished; it keeps no checkpoint: "
                         "run it again to start over\n")
        sys.stderr.flush()
        raise SystemExit(130)

    previous = signal.signal(signal.SIGINT, handler)
    ctx.call_on_close(lambda: signal.signal(signal.SIGINT, previous))


def build_app() -> typer.Typer:
    """Build the ``maqp`` typer app, registering every ``maqp.cli.<module>.register``."""
    app = typer.Typer(
        name="maqp",
        help="Safe RGBD grasp detection around human hands (Multimodal Adversarial Quality Policy).",
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_show_locals=False,
        # plain (click) help: every character of a help string is shown as written (rich markup ate "[min, max]"
        # and tagged flags, even --help, as <bool>); see tests/cli/test_help.py
        rich_markup_mode=None,
        context_settings={"max_content_width": 120},
    )

    @app.callback(invoke_without_command=True)
    def _root(
        ctx: typer.Context,
        version: bool = typer.Option(False, "--version", help="Print the version and exit.", is_eager=True),
        verbose: bool = typer.Option(False, "--verbose", "-v",
                                     help="Also show third-party log output (the TensorFlow Lite / absl / glog lines "
                                          "of mediapipe, hidden by default) and other libraries' warnings in full "
                                          "(by default one line each)."),
    ) -> None:
        if version:
            typer.echo(maqp.__version__)
            raise typer.Exit()
        quiet_third_party_logs(verbose)
        # every command: a warning is one line "warning: ..." on stderr, once per message (maqp.cli._common)
        from maqp.cli._common import one_line_warnings

        ctx.with_resource(one_line_warnings())
        _stop_cleanly_on_ctrl_c(ctx)

    import maqp.cli as cli_pkg

    for info in sorted(pkgutil.iter_modules(cli_pkg.__path__), key=lambda m: m.name):
        if info.name in {"main"} or info.name.startswith("_"):
            continue
        module = importlib.import_module(f"maqp.cli.{info.name}")
        register = getattr(module, "register", None)
        if callable(register):
            register(app)
    return app


def main() -> None:
    build_app()()


if __name__ == "__main__":  # pragma: no cover
    main()

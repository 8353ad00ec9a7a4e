"""Entry point of the ``maqp`` command line."""

from __future__ import annotations

import importlib
import pkgutil

import typer

import maqp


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
        version: bool = typer.Option(False, "--version", help="Print the version and exit.", is_eager=True),
    ) -> None:
        if version:
            typer.echo(maqp.__version__)
            raise typer.Exit()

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

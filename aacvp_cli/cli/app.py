"""The ``aacvp`` Typer app: global flags, and the one place where commands are registered.

Every command module exposes ``register(app)``; importing a command module must stay cheap
(no torch, no open3d at import time) so that ``aacvp --help`` is fast.
"""

from __future__ import annotations

import importlib
from typing import Annotated

import typer

from aacvp_cli import __version__
from aacvp_cli.allocator import keep_freed_memory
from aacvp_cli.cli.console import setup_logging, state

EPILOG = (
    "Exit codes: 0 ok | 1 runtime failure (some images failed, internal error) | "
    "2 input error (bad path, bad option, unreadable data; one line says what to fix)."
)

#: Command modules, in the order their commands appear in ``--help``.
COMMAND_MODULES = [
    "aacvp_cli.cli.depth",
    "aacvp_cli.cli.fuse",
    "aacvp_cli.cli.synth",
    "aacvp_cli.cli.train",
    "aacvp_cli.cli.adapt",
    "aacvp_cli.cli.views",
    "aacvp_cli.cli.refine",
    "aacvp_cli.cli.export",
    "aacvp_cli.cli.eval",
]

app = typer.Typer(
    name="aacvp",
    help="Dense 3D reconstruction of COLMAP projects with AACVP-MVSNet (CPU or GPU).",
    epilog=EPILOG,
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"aacvp {__version__}")
        raise typer.Exit()


@app.callback()
def main_callback(
    verbose: Annotated[
        int, typer.Option("--verbose", "-v", count=True, help="More log output (-vv: more).")
    ] = 0,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Only warnings and errors.")] = False,
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks on errors.")] = False,
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version."),
    ] = False,
) -> None:
    """Global options; see each command's --help."""
    state.verbosity, state.quiet, state.debug = verbose, quiet, debug
    setup_logging(verbose, quiet)
    keep_freed_memory()


def _register_all() -> None:
    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).register(app)


_register_all()


def main() -> None:
    """Console-script entry point."""
    app()

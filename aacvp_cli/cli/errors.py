"""Turn exceptions into the documented exit codes (0 ok, 1 runtime failure, 2 input error)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import typer
from rich.markup import escape

from aacvp_cli.cli.console import console, state
from aacvp_cli.errors import AacvpError, InputError

EXIT_OK, EXIT_FAILURE, EXIT_INPUT = 0, 1, 2


def handle_errors(func: Callable[..., Any]) -> Callable[..., Any]:
    """Wrap a command: user errors print one red line and exit 2, runtime errors exit 1.

    With ``--debug`` the exception propagates with its traceback.
    """

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except (typer.Exit, typer.Abort):
            raise
        except InputError as exc:
            if state.debug:
                raise
            console.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False, soft_wrap=True)
            raise typer.Exit(EXIT_INPUT) from None
        except KeyboardInterrupt:
            if state.debug:
                raise
            console.print(
                "[yellow]interrupted[/yellow]: finished outputs are kept; rerun to resume."
            )
            raise typer.Exit(130) from None
        except AacvpError as exc:
            if state.debug:
                raise
            console.print(f"[red]failed:[/red] {escape(str(exc))}", highlight=False,
                          soft_wrap=True)
            raise typer.Exit(EXIT_FAILURE) from None
        except Exception as exc:  # noqa: BLE001 - the last line of defence for users
            if state.debug:
                raise
            console.print(
                f"[red]internal error:[/red] {type(exc).__name__}: {escape(str(exc))} "
                "(rerun with --debug for the traceback)",
                highlight=False,
                soft_wrap=True,
            )
            raise typer.Exit(EXIT_FAILURE) from None

    return wrapper

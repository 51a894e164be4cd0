"""Shared pieces of the CLI tests: invoking the app and checking one-line input errors."""

from __future__ import annotations

from typer.testing import CliRunner

from aacvp_cli.cli.app import app

runner = CliRunner()


def run(*args):
    """Invoke ``aacvp`` with ``args`` (each turned into a string)."""
    return runner.invoke(app, [str(a) for a in args])


def assert_input_error(result, *fragments: str) -> str:
    """Exit 2 with exactly one non-empty stderr line, starting ``error:``, holding fragments."""
    assert result.exit_code == 2, (result.exit_code, result.output)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]

"""Terminal output of every command: rich tables for people, one JSON object for scripts,
errors as one line.

    json_output: bool = JSON             # the one --json flag
    print_json(result)                   # exactly one JSON object on stdout
    fail("no router at ...")             # "error: ..." on stderr, exit status 1
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping
from typing import Any, NoReturn

import typer
from rich.console import Console
from rich.table import Table

console = Console(stderr=True)  # progress and logs; stdout stays clean for --json
out = Console()  # tables and results on stdout

JSON = typer.Option(False, "--json", help="print one JSON object on stdout")


def print_json(result: object, indent: int | None = None) -> None:
    """Exactly one JSON object on stdout (numpy scalars as floats)."""
    sys.stdout.write(json.dumps(result, default=float, indent=indent) + "\n")
    sys.stdout.flush()


def error_line(message: str) -> None:
    """One clear line on stderr: `error: message` (never wrapped at the terminal's width:
    one line a log or a grep keeps whole)."""
    console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)


def fail(message: str) -> NoReturn:
    """error_line, then exit status 1."""
    error_line(message)
    raise typer.Exit(1)


def emit(result: Mapping[str, Any], as_json: bool, title: str) -> None:
    """--json: exactly one JSON object on stdout. Otherwise a table per section."""
    if as_json:
        print_json(result)
        return
    for section, values in result.items():
        if isinstance(values, Mapping):
            table = Table(title=f"{title}: {section}", show_header=True)
            table.add_column("metric")
            table.add_column("value", justify="right")
            for k, v in values.items():
                table.add_row(str(k), f"{v:.4g}" if isinstance(v, float) else str(v))
            out.print(table)
        else:
            out.print(f"{section}: {values}")

"""Turn the library's expected errors into one clear line and exit status 2."""

from __future__ import annotations

import functools
import sys

import typer
from rich.console import Console

err_console = Console(stderr=True)

# Expected failures: bad input the user can fix. Anything else is a bug and keeps its traceback.
EXPECTED = (ValueError, FileNotFoundError, PermissionError, KeyError, RuntimeError)


def clean_errors(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except EXPECTED as exc:
            name = type(exc).__name__
            msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
            err_console.print(f"[bold red]error[/] ({name}): {msg}", highlight=False)
            sys.exit(2)

    return wrapper

"""Turn the library's expected errors into one clear line and exit status 2."""

from __future__ import annotations

import functools
import sys

import typer
from rich.console import Console
from rich.text import Text

from stamp_deploy.world.dataset import DatasetError

err_console = Console(stderr=True)

# Expected failures: bad input the user can fix (every input error of the
# library is a ValueError subclass or DatasetError). Anything else is a bug
# and keeps its traceback.
EXPECTED = (ValueError, DatasetError, FileNotFoundError, FileExistsError, PermissionError)


def clean_errors(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except EXPECTED as exc:
            message = Text("error", style="bold red")
            message.append(f" ({type(exc).__name__}): {exc}")  # plain text: paths and lists are not markup
            err_console.print(message, highlight=False, soft_wrap=True)
            sys.exit(2)

    return wrapper

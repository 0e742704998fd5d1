"""Turn the library's expected errors into one clear line and exit status 2.

A vehicle installs the package without the training side (pack, runtime, `stamp verify` without parity,
`stamp keys`, `stamp group`, and `stamp serve` with the `serve` extra); a command that needs an extra that is
not installed names it instead of ending in a traceback."""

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

# Top-level modules of the optional parts (pyproject.toml, [project.optional-dependencies]) -> their extra.
EXTRA_OF = {
    **dict.fromkeys(("torch", "onnxscript", "shapely", "matplotlib", "PIL", "yaml", "pypcd4"), "train"),
    **dict.fromkeys(("kserve", "fastapi", "uvicorn", "grpc"), "serve"),
}


def missing_extra(exc: ModuleNotFoundError) -> str | None:
    """The extra whose module ``exc`` did not find (``train`` for torch, ...), or None for any other module."""
    return EXTRA_OF.get((exc.name or "").split(".")[0])


def clean_errors(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except EXPECTED as exc:
            _fail(f" ({type(exc).__name__}): {exc}")
        except ModuleNotFoundError as exc:
            extra = missing_extra(exc)
            if extra is None:
                raise
            _fail(
                f": this command needs the {extra} extra (no module named {exc.name!r}); "
                f"install it: pip install 'stamp-deploy[{extra}]'"
            )

    return wrapper


def _fail(text: str):
    message = Text("error", style="bold red")
    message.append(text)  # plain text: paths and lists are not markup
    err_console.print(message, highlight=False, soft_wrap=True)
    sys.exit(2)

"""Shared command-line plumbing: one-line user errors, argument types and output-path checks.

Every entry point (``csnap``, ``python -m csnap_lib``, ``.dataset``, ``.train``, ``.evaluate``, ``.bench``)
runs its ``main`` through :func:`run_cli`: a user error (a bad path or file, missing weights, a bad
argument) becomes one line ``error: ...`` on stderr and exit status 2; any other exception keeps its
traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


class UserError(ValueError):
    """An error in what the user asked for (not in the program): shown as one line, exit status 2."""


USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError,
               PermissionError)
"""The exception classes :func:`run_cli` reports as one line (``dataset.SceneFileError`` is a ``ValueError``)."""


def run_cli(main, argv=None, prog: str | None = None) -> int:
    """Run ``main(argv)``; a user error prints ``error: ...`` (one line) on stderr and returns 2, else 0.

    ``main`` may return an int exit status (used as is) or anything else (status 0).
    """
    try:
        status = main(argv)
    except USER_ERRORS as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"{prog + ': ' if prog else ''}error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return status if isinstance(status, int) and not isinstance(status, bool) else 0


def int_at_least(lo: int):
    """An argparse ``type``: an integer >= ``lo`` (else a usage error naming what came)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, got {text!r}") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, got {value}")
        return value

    parse.__name__ = f"integer >= {lo}"
    return parse


def positive_int(text: str) -> int:
    """An argparse ``type``: an integer >= 1."""
    return int_at_least(1)(text)


def non_negative_int(text: str) -> int:
    """An argparse ``type``: an integer >= 0."""
    return int_at_least(0)(text)


def unit_float(text: str) -> float:
    """An argparse ``type``: a number in [0, 1]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {value}")
    return value


def output_file_problem(path, suffixes=None) -> str | None:
    """What is wrong with ``path`` as a file to write (``None``: nothing): a folder, a parent that is a file,
    or (with ``suffixes``, e.g. ``{".png", ".pdf"}``) an extension not in ``suffixes``."""
    path = Path(path)
    if path.is_dir():
        return f"{path} is a folder; expected a file name (e.g. {path / 'result.png'})"
    blocker = _file_ancestor(path)
    if blocker is not None:
        return f"cannot write {path}: {blocker} is a file, not a folder"
    if suffixes is not None and path.suffix.lower() not in suffixes:
        return (f"{path}: unknown file type {path.suffix or '(no extension)'!r}; expected one of "
                f"{', '.join(sorted(suffixes))}")
    return None


def _file_ancestor(path: Path) -> Path | None:
    """The nearest existing ancestor of ``path`` when it is a file (so nothing can be created below it), else None."""
    parent = next((p for p in path.parents if p.exists()), None)
    return parent if parent is not None and not parent.is_dir() else None


def output_dir_problem(path) -> str | None:
    """What is wrong with ``path`` as a folder to write into (``None``: nothing)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        return f"{path} is a file; expected a folder (it would hold the output files)"
    blocker = _file_ancestor(path)
    if blocker is not None:
        return f"cannot create the folder {path}: {blocker} is a file, not a folder"
    return None


def figure_suffixes() -> set:
    """File extensions matplotlib can save a figure as (``{".png", ".pdf", ...}``)."""
    # matplotlib is loaded only by the commands that save a figure (the others start faster)
    from matplotlib.backend_bases import FigureCanvasBase

    return {"." + ext for ext in FigureCanvasBase.get_supported_filetypes()}

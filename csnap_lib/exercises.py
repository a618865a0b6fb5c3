"""One way to check the notebooks' exercises, and the student copies without the answers (all notebooks).

A notebook registers each exercise once with :func:`exercise` (a checker and a hint) and the student calls
:func:`check` with an answer. A checker compares the answer with the library's implementation or with an
invariant, so it never needs to show the expected value. The verdict is one line:

    exercise 01.2 (back-projection): correct
    exercise 01.2 (back-projection): not quite. Hint: ...
    exercise 01.2 (back-projection): not attempted

An answer is usually a function the student writes. :func:`check` calls it with no arguments when the
checker expects a value (``takes="value"``), or hands the function to the checker (``takes="function"``).
An answer that raises ``NotImplementedError`` (the stub of a student copy) is "not attempted"; any other
error is reported with its type and message, never as a traceback, so the notebook runs on.

Solutions in the committed notebooks sit between ``### BEGIN SOLUTION`` and ``### END SOLUTION`` lines
(nbgrader's convention). ``python -m csnap_lib.exercises student`` (``make student``) writes the student
copies: nbgrader's ``ClearSolutions`` replaces each solution block with a stub that raises
``NotImplementedError``, the outputs of those cells are cleared, and the rest is kept as committed.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .cli import output_dir_problem, run_cli
from .paths import REPO_ROOT

BEGIN, END = "### BEGIN SOLUTION", "### END SOLUTION"
STUB = 'raise NotImplementedError("exercise {label}: write your code here")'
EXPECT_ENV = "CSNAP_EXPECT_SOLVED"  # set to 1: a wrong answer raises (the tests of the committed solutions)


class ExerciseNotSolved(AssertionError):
    """Raised by :func:`check` when ``CSNAP_EXPECT_SOLVED=1`` and an answer is wrong."""


@dataclass
class Exercise:
    """A registered exercise: ``label`` like ``"01.2"``, a short ``title``, the ``checker`` and a ``hint``."""

    label: str
    title: str
    checker: Callable
    hint: str
    takes: str = "value"


_REGISTRY: dict[str, Exercise] = {}


def exercise(label: str, title: str, hint: str, takes: str = "value"):
    """Decorator: register ``checker(answer) -> bool`` as exercise ``label`` (notebooks 00-10).

    ``takes="value"``: the answer is computed first (a function is called with no arguments);
    ``takes="function"``: the checker receives the student's function and calls it itself. The ``hint``
    must help without giving the answer away.
    """
    if takes not in ("value", "function"):
        raise ValueError(f"takes must be 'value' or 'function', got {takes!r}")

    def register(checker: Callable) -> Callable:
        _REGISTRY[label] = Exercise(label, title, checker, hint, takes)
        return checker

    return register


def _verdict(ex: Exercise, answer) -> tuple[str, str]:
    """``("correct" | "not quite" | "not attempted", detail)`` for one answer."""
    try:
        if ex.takes == "value" and callable(answer):
            answer = answer()
        if answer is None or answer is Ellipsis:
            return "not attempted", ""
        ok = ex.checker(answer)
    except NotImplementedError:
        return "not attempted", ""
    except Exception as err:  # a student's bug: say what it was, keep the notebook going
        return "not quite", f"your code raised {type(err).__name__}: {err}"
    return ("correct", "") if bool(ok) else ("not quite", "")


def check(label: str, answer) -> bool:
    """Check ``answer`` against exercise ``label``; prints one verdict line and returns ``True`` or ``False``.

    A wrong answer gets the exercise's hint (never the expected value); an unsolved one (``None``, or a
    stub raising ``NotImplementedError``) is "not attempted". With the environment variable
    ``CSNAP_EXPECT_SOLVED=1`` (``make test``) a wrong answer raises :class:`ExerciseNotSolved`, so a broken
    solution fails its notebook; "not attempted" never raises (the student copies run to the end).
    """
    if label not in _REGISTRY:
        raise KeyError(f"no exercise {label!r}; registered: {', '.join(_REGISTRY) or 'none'}")
    ex = _REGISTRY[label]
    verdict, detail = _verdict(ex, answer)
    line = f"exercise {label} ({ex.title}): {verdict}"
    if verdict == "not quite":
        line += f". {detail + '. ' if detail else ''}Hint: {ex.hint}"
    print(line)
    if verdict == "not quite" and os.environ.get(EXPECT_ENV) == "1":
        raise ExerciseNotSolved(line)
    return verdict == "correct"


# ---- student copies ---------------------------------------------------------------------------------
def _solution_cells(nb) -> list[int]:
    """Indices of the code cells that hold a solution block."""
    return [i for i, c in enumerate(nb.cells) if c.cell_type == "code" and BEGIN in c.source]


def student_copy(nb):
    """A student copy of a notebook (an ``nbformat`` node): every solution block becomes a stub that raises
    ``NotImplementedError`` and the outputs of those cells are cleared; the rest stays as committed.

    The stripping is nbgrader's ``ClearSolutions`` preprocessor, run cell by cell so that each stub names its
    exercise (the cell's ``csnap_exercise`` metadata, else its position).
    """
    from nbgrader.preprocessors import ClearSolutions  # nbgrader: the optional `teaching` extra

    nb = copy.deepcopy(nb)
    for n, i in enumerate(_solution_cells(nb), start=1):
        cell = nb.cells[i]
        label = cell.metadata.get("csnap_exercise", str(n))
        clear = ClearSolutions(code_stub={"python": STUB.format(label=label)}, enforce_metadata=False)
        cell, _ = clear.preprocess_cell(cell, {"language": "python"}, i)
        cell.outputs, cell.execution_count = [], None
        cell.metadata.pop("jupyter", None)  # show the stub, not a collapsed cell
        nb.cells[i] = cell
    nb.metadata.pop("widgets", None)  # saved widget state would show the solved notebook's widgets
    return nb


def write_student_copies(notebooks, out_dir) -> list[Path]:
    """Write :func:`student_copy` of each notebook path into ``out_dir`` (same file names); returns the paths."""
    # local: nbformat (the `course` extra) takes seconds to import (its jsonschema format checkers), and every
    # notebook imports this module for check(); only the student copies need it
    import nbformat

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for path in notebooks:
        path = Path(path)
        nb = nbformat.read(path, as_version=4)
        target = out_dir / path.name
        tmp = target.with_name(target.name + ".tmp")
        nbformat.write(student_copy(nb), tmp)
        tmp.replace(target)  # atomic: an interrupted run leaves no half-written copy
        written.append(target)
    return written


def main(argv=None) -> int:
    """``python -m csnap_lib.exercises student [--out DIR]``: the student copies of ``notebooks/NN_*.ipynb``."""
    parser = argparse.ArgumentParser(prog="python -m csnap_lib.exercises", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    st = sub.add_parser("student", help="write the student copies (solutions replaced by stubs)")
    st.add_argument("--out", default=str(REPO_ROOT / "student"), help="output folder (default: student/)")
    args = parser.parse_args(argv)
    if output_dir_problem(args.out):
        parser.error(f"argument --out: {output_dir_problem(args.out)}")
    notebooks = sorted((REPO_ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
    written = write_student_copies(notebooks, args.out)
    for p in written:
        print(f"wrote {p.relative_to(REPO_ROOT) if p.is_relative_to(REPO_ROOT) else p}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))

"""The committed notebooks follow the course skeleton and were executed cleanly, top to bottom, in course mode.

Every ``notebooks/NN_*.ipynb`` gets its own test ids. Each check is a function that returns a list of
problems (empty = fine); the checks themselves are tested on small synthetic notebooks at the bottom, so a
check that could never fail would be caught.
"""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import pytest

from csnap_lib.exercises import BEGIN, END

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("[0-9][0-9]_*.ipynb"))

MAX_CODE_LINES = 40
MAX_BYTES = 2 * 1024 * 1024
ENDING_HEADINGS = ("## Summary", "## Exercises", "## Check your understanding", "## References")
ABSOLUTE_PATH_MARKERS = ("/work/", "/home/", "/root/", "/tmp/", "/Users/", "C:\\")
TEXT_MIMES = ("text/plain", "text/html", "text/markdown", "text/latex", "application/json")


# ----------------------------------------------------------------------------------------------- helpers
def _load(path: Path) -> dict:
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def _source(cell) -> str:
    src = cell.get("source", "")
    return "".join(src) if isinstance(src, list) else src


def _cells(nb, kind):
    return [c for c in nb.get("cells", []) if c.get("cell_type") == kind]


def _headings(nb) -> list[str]:
    """Markdown headings (lines starting with '#') of all markdown cells in order, outside code fences."""
    out = []
    for cell in _cells(nb, "markdown"):
        fenced = False
        for line in _source(cell).splitlines():
            if line.lstrip().startswith("```"):
                fenced = not fenced
            elif not fenced and re.match(r"#{1,6} ", line):
                out.append(line.strip())
    return out


def _output_texts(cell) -> list[str]:
    """The text of a code cell's outputs (streams, text mime types, tracebacks); images are skipped."""
    texts = []
    for out in cell.get("outputs", []):
        if "text" in out:
            texts.append(_source({"source": out["text"]}))
        for mime, value in out.get("data", {}).items():
            if mime in TEXT_MIMES:
                texts.append(value if isinstance(value, str) else "".join(value) if isinstance(value, list)
                             else json.dumps(value))
        texts.extend(out.get("traceback", []))
    return texts


# ------------------------------------------------------------------------------------------------ checks
def skeleton_problems(nb, stem: str) -> list[str]:
    """Title `# NN · `, 'You will' / prerequisites / run time before section 1, sections 1..n, ending headings."""
    problems = []
    cells = nb.get("cells", [])
    prefix = stem[:2]
    if not cells or cells[0].get("cell_type") != "markdown":
        return ["the first cell must be a markdown cell with the title"]
    if not _source(cells[0]).startswith(f"# {prefix} · "):
        problems.append(f"the first cell must start with '# {prefix} · ' (got {_source(cells[0])[:40]!r})")
    heads = _headings(nb)
    numbered = [h for h in heads if re.match(r"## \d+\. ", h)]
    if not numbered:
        problems.append("no numbered section '## 1. ...'")
    else:
        numbers = [int(re.match(r"## (\d+)\.", h).group(1)) for h in numbered]
        if numbers != list(range(1, len(numbers) + 1)):
            problems.append(f"numbered sections must run 1, 2, 3, ... in order, got {numbers}")
    positions = []
    for h in ENDING_HEADINGS:
        if h not in heads:
            problems.append(f"missing heading {h!r}")
        else:
            positions.append(heads.index(h))
    if len(positions) == len(ENDING_HEADINGS) and positions != sorted(positions):
        problems.append(f"headings {ENDING_HEADINGS} must appear in this order")
    if numbered and positions and heads.index(numbered[-1]) > min(positions):
        problems.append("numbered sections must come before '## Summary'")
    # the goals cell: before the first numbered section
    first_section = next((i for i, c in enumerate(cells) if c.get("cell_type") == "markdown"
                          and re.search(r"^## 1\. ", _source(c), re.M)), len(cells))
    intro = " ".join(_source(c) for c in cells[:first_section] if c.get("cell_type") == "markdown")
    for phrase in ("You will", "Prerequisites", "Run time"):
        if phrase not in intro:
            problems.append(f"the introduction (before '## 1.') must mention {phrase!r}")
    return problems


MIN_EXERCISES, MIN_CODE_EXERCISES = 3, 2
VERDICT = re.compile(r"^exercise (\d\d\.\d+) \(.*\): (correct|not quite|not attempted)", re.M)


def exercise_problems(nb, stem: str) -> list[str]:
    """Exercises the csnap_lib.exercises way: enough of them, solutions marked, collapsed, all correct.

    Each exercise cell (metadata ``csnap_exercise``) holds one ``### BEGIN/END SOLUTION`` block and calls
    ``exercises.check``; at least two are code the student writes (a ``def`` whose body is the solution); the
    committed outputs say "correct" for every one; no checker output shows an expected value. An exercise asks for
    code when its function takes inputs (``def f(x, ...)``); ``def answer_1():`` asks for a value.
    """
    problems = []
    cells = nb.get("cells", [])
    ex = [(i, c) for i, c in enumerate(cells) if c.get("cell_type") == "code" and "csnap_exercise" in c.get("metadata", {})]
    if len(ex) < MIN_EXERCISES:
        problems.append(f"{len(ex)} exercise cells (metadata csnap_exercise), at least {MIN_EXERCISES} expected")
    code_ex = 0
    for i, c in ex:
        src, label = _source(c), c["metadata"]["csnap_exercise"]
        if not label.startswith(stem[:2] + "."):
            problems.append(f"cell {i}: exercise label {label!r} must start with {stem[:2]!r}.")
        if src.count(BEGIN) != 1 or src.count(END) != 1 or src.index(BEGIN) > src.index(END):
            problems.append(f"cell {i}: exercise {label} needs one {BEGIN!r} ... {END!r} block")
            continue
        if f'exercises.check("{label}"' not in src:
            problems.append(f"cell {i}: exercise {label} must call exercises.check({label!r}, ...)")
        if not c["metadata"].get("jupyter", {}).get("source_hidden"):
            problems.append(f"cell {i}: exercise {label} must be collapsed (jupyter.source_hidden)")
        if re.search(r"^def \w+\(\s*[A-Za-z_*]", src[:src.index(BEGIN)], re.M):  # a function of inputs
            code_ex += 1
        verdicts = VERDICT.findall("".join(_output_texts(c)))
        if [v for lab, v in verdicts if lab == label] != ["correct"]:
            problems.append(f"cell {i}: the committed output of exercise {label} must say 'correct' once, got {verdicts}")
    if ex and code_ex < MIN_CODE_EXERCISES:
        problems.append(f"{code_ex} exercises ask for code (more than a one-line value), at least {MIN_CODE_EXERCISES}")
    for i, c in enumerate(cells):
        text = "".join(_output_texts(c)) if c.get("cell_type") == "code" else ""
        if re.search(r"expected\s*:?\s*[-\d(\[]", text):
            problems.append(f"cell {i}: a checker output shows an expected value")
        if c.get("cell_type") == "code" and BEGIN in _source(c) and "csnap_exercise" not in c.get("metadata", {}):
            problems.append(f"cell {i}: a solution block outside an exercise cell (metadata csnap_exercise)")
    return problems


KERNEL = "csnap-course"  # the kernel `make setup` registers (Makefile KERNEL)


def kernel_problems(nb) -> list[str]:
    name = nb.get("metadata", {}).get("kernelspec", {}).get("name")
    return [] if name == KERNEL else [f"kernelspec name must be {KERNEL!r}, got {name!r}"]


def execution_problems(nb) -> list[str]:
    """Every code cell executed, in order (counts 1, 2, 3, ...), with no error output."""
    problems = []
    counts = []
    for i, cell in enumerate(nb.get("cells", [])):
        if cell.get("cell_type") != "code":
            continue
        if not _source(cell).strip():
            problems.append(f"cell {i} is an empty code cell")
            continue
        counts.append(cell.get("execution_count"))
        for out in cell.get("outputs", []):
            if out.get("output_type") == "error":
                problems.append(f"cell {i} has an error output ({out.get('ename')}: {out.get('evalue')})")
    if None in counts:
        problems.append(f"{counts.count(None)} code cell(s) were never executed")
    elif counts != list(range(1, len(counts) + 1)):
        problems.append(f"execution counts must be 1, 2, 3, ... (one in-order run), got {counts}")
    return problems


def setup_cell_problems(nb) -> list[str]:
    """The first code cell picks the preset, seeds, and prints CSNAP_FAST; committed outputs are course mode."""
    code = _cells(nb, "code")
    if not code:
        return ["no code cells"]
    setup = code[0]
    src = _source(setup)
    problems = [f"the setup cell must call {name}" for name in ("preset(", "seed_everything(", "fast_mode()")
                if name not in src]
    printed = "".join(_output_texts(setup))
    if "CSNAP_FAST=" not in printed:
        problems.append("the setup cell must print CSNAP_FAST=...")
    elif "CSNAP_FAST=0 -> preset 'course'" not in printed:
        problems.append("committed outputs must come from a course-mode run (CSNAP_FAST=0, preset 'course')")
    return problems


def size_problems(nb, n_bytes: int) -> list[str]:
    problems = []
    if n_bytes > MAX_BYTES:
        problems.append(f"file is {n_bytes / 1e6:.2f} MB, more than {MAX_BYTES / 1e6:.1f} MB")
    for i, cell in enumerate(nb.get("cells", [])):
        n_lines = len(_source(cell).rstrip("\n").splitlines())
        if cell.get("cell_type") == "code" and n_lines > MAX_CODE_LINES:
            problems.append(f"code cell {i} has {n_lines} lines (at most {MAX_CODE_LINES})")
    return problems


def path_problems(nb) -> list[str]:
    """No machine-specific absolute paths in sources or text outputs, no '../' in code."""
    problems = []
    for i, cell in enumerate(nb.get("cells", [])):
        texts = [("source", _source(cell))] + [("output", t) for t in _output_texts(cell)]
        for where, text in texts:
            for marker in ABSOLUTE_PATH_MARKERS:
                if marker in text:
                    problems.append(f"cell {i} {where} contains an absolute path ({marker!r})")
        if cell.get("cell_type") == "code" and "../" in _source(cell):
            problems.append(f"cell {i} uses a relative '../' path (use csnap_lib.paths)")
    return problems


def _top_level_nodes(tree):
    """The nodes a cell runs when it runs: everything outside function bodies and lambdas."""
    stack = list(tree.body)
    while stack:
        node = stack.pop()
        yield node
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            stack.extend(ast.iter_child_nodes(node))


def widget_problems(nb) -> list[str]:
    """No cell writes into an ``ipywidgets.Output`` while the notebook runs (only its callbacks may).

    Why: a headless executor (nbclient, as the tests and nbconvert run notebooks) answers such output on the
    kernel's shell channel while it waits for the cell's reply, which can stall the cell until its timeout.
    """
    trees = []
    for cell in _cells(nb, "code"):
        try:
            trees.append(ast.parse("\n".join(line for line in _source(cell).splitlines()
                                             if not line.lstrip().startswith(("%", "!")))))
        except SyntaxError:
            continue
    outputs = {t.id for tree in trees for node in ast.walk(tree) if isinstance(node, ast.Assign)
               and isinstance(node.value, ast.Call) and getattr(node.value.func, "attr", None) == "Output"
               for t in node.targets if isinstance(t, ast.Name)}

    def writes(node) -> bool:
        return any(isinstance(n, ast.With) and any(isinstance(i.context_expr, ast.Name) and i.context_expr.id in outputs
                                                   for i in n.items) for n in ast.walk(node))

    writers = {n.name for tree in trees for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and writes(n)}
    problems = []
    for k, tree in enumerate(trees):
        for node in _top_level_nodes(tree):
            called = isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in writers
            if called or (isinstance(node, ast.With) and writes(node)):
                problems.append(f"code cell {k} writes into an Output widget while the notebook runs "
                                f"(draw the starting figure directly; fill the Output only in a callback)")
                break
    return problems


ALL_CHECKS = {
    "skeleton": lambda nb, path: skeleton_problems(nb, path.stem),
    "kernel": lambda nb, path: kernel_problems(nb),
    "execution": lambda nb, path: execution_problems(nb),
    "setup_cell": lambda nb, path: setup_cell_problems(nb),
    "size": lambda nb, path: size_problems(nb, path.stat().st_size),
    "paths": lambda nb, path: path_problems(nb),
    "exercises": lambda nb, path: exercise_problems(nb, path.stem),
    "widgets": lambda nb, path: widget_problems(nb),
}


# --------------------------------------------------------------------------------- the committed notebooks
@pytest.mark.parametrize("check", list(ALL_CHECKS))
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook(path, check):
    problems = ALL_CHECKS[check](_load(path), path)
    assert not problems, f"{path.name}:\n  " + "\n  ".join(problems)


def test_notebook_names_are_unique_and_numbered():
    prefixes = [p.stem[:2] for p in NOTEBOOKS]
    assert len(prefixes) == len(set(prefixes)), f"two notebooks share a number: {prefixes}"
    for p in NOTEBOOKS:
        assert re.fullmatch(r"\d\d_[a-z0-9_]+", p.stem), f"{p.name}: expected NN_snake_case.ipynb"


# --------------------------------------------------------------------------------- the checks themselves
def _md(text):
    return {"cell_type": "markdown", "metadata": {}, "source": text}


def _code(text, count, outputs=()):
    return {"cell_type": "code", "metadata": {}, "source": text, "execution_count": count,
            "outputs": list(outputs)}


def _stream(text):
    return {"output_type": "stream", "name": "stdout", "text": text}


def _exercise(label, count, code=True):
    head, body = ("def f(x):", "    return 2 * x") if code else ("def f():", "    return 7")
    src = (f"{head}\n    {BEGIN}\n{body}\n    {END}\n\n\n_ = exercises.check(\"{label}\", f)")
    cell = _code(src, count, [_stream(f"exercise {label} (a title): correct\n")])
    cell["metadata"] = {"csnap_exercise": label, "jupyter": {"source_hidden": True}}
    return cell


def _good_notebook():
    return {
        "metadata": {"kernelspec": {"name": KERNEL, "display_name": "Python 3"}},
        "nbformat": 4, "nbformat_minor": 5,
        "cells": [
            _md("# 07 · A title\nA subtitle."),
            _md("**You will:**\n- learn\n\n**Prerequisites:** 06\n\n**Run time:** 1 min"),
            _code("cfg = preset()\nprint(f'CSNAP_FAST={int(fast_mode())}')\nrng = seed_everything(0)", 1,
                  [_stream("CSNAP_FAST=0 -> preset 'course'\n")]),
            _md("## 1. First\nprose"),
            _code("x = 1\nassert x == 1", 2),
            _md("## 2. Second"),
            _md("## Summary\n- done"),
            _md("## Exercises"),
            _code("from csnap_lib import exercises", 3),
            *[_exercise(f"07.{k}", 3 + k, code=k < 3) for k in (1, 2, 3)],
            _md("## Check your understanding\n1. why?"),
            _md("## References\n- the paper"),
        ],
    }


def _all_problems(nb, stem="07_a_title", n_bytes=1000):
    return (skeleton_problems(nb, stem) + kernel_problems(nb) + execution_problems(nb)
            + setup_cell_problems(nb) + size_problems(nb, n_bytes) + path_problems(nb)
            + exercise_problems(nb, stem) + widget_problems(nb))


def test_checks_accept_a_good_notebook():
    assert _all_problems(_good_notebook()) == []


@pytest.mark.parametrize("mutate, expected", [
    (lambda nb: nb["cells"][0].update(source="# 7 · A title"), "must start with '# 07 · '"),
    (lambda nb: nb["cells"].pop(1), "must mention 'You will'"),
    (lambda nb: nb["cells"][5].update(source="## 3. Second"), "must run 1, 2, 3"),
    (lambda nb: nb["cells"].pop(12), "missing heading '## Check your understanding'"),
    (lambda nb: nb["cells"].insert(3, nb["cells"].pop(6)), "before '## Summary'"),
    (lambda nb: nb["cells"].insert(6, nb["cells"].pop(13)), "must appear in this order"),
    (lambda nb: nb["cells"].pop(9), "at least 3 expected"),
    (lambda nb: nb["cells"][9].update(source="def f():\n    return 1"), "needs one"),
    (lambda nb: nb["cells"][9]["metadata"].pop("jupyter"), "must be collapsed"),
    (lambda nb: nb["cells"][9].update(outputs=[_stream("exercise 07.1 (a title): not quite. Hint: h\n")]),
     "must say 'correct'"),
    (lambda nb: nb["cells"][9].update(source=nb["cells"][9]["source"].replace("check(\"07.1\"", "check(\"07.2\"")),
     "must call exercises.check"),
    (lambda nb: [nb["cells"][k]["metadata"].update(csnap_exercise=f"06.{k}") for k in (9,)], "must start with '07'"),
    (lambda nb: [nb["cells"][k].update(source=nb["cells"][k]["source"].replace("def f(x):", "def f():"))
                 for k in (9, 10)], "at least 2"),
    (lambda nb: nb["cells"][4]["outputs"].append(_stream("not quite: expected 0.667\n")), "expected value"),
    (lambda nb: nb["cells"][4].update(source=f"{BEGIN}\nx = 1\n{END}"), "outside an exercise cell"),
    (lambda nb: nb["metadata"]["kernelspec"].update(name="python3"), "kernelspec name"),
    (lambda nb: nb["cells"][4].update(execution_count=None), "never executed"),
    (lambda nb: nb["cells"][4].update(execution_count=5), "execution counts must be 1, 2, 3"),
    (lambda nb: nb["cells"][4]["outputs"].append({"output_type": "error", "ename": "E", "evalue": "x",
                                                  "traceback": []}), "error output"),
    (lambda nb: nb["cells"].insert(5, _code("  \n", None)), "empty code cell"),
    (lambda nb: nb["cells"][2].update(outputs=[]), "must print CSNAP_FAST"),
    (lambda nb: nb["cells"][2].update(outputs=[_stream("CSNAP_FAST=1 -> preset 'tiny'\n")]), "course-mode run"),
    (lambda nb: nb["cells"][4].update(source="\n".join(["x = 1"] * 41)), "has 41 lines"),
    (lambda nb: nb["cells"][4].update(source="open('../data_small/x')"), "relative '../' path"),
    (lambda nb: nb["cells"][4]["outputs"].append(_stream("saved to /home/me/x.npz\n")), "absolute path"),
    (lambda nb: nb["cells"][3].update(source="## 1. First\nsee /tmp/x"), "absolute path"),
    (lambda nb: nb["cells"][4].update(source="out = widgets.Output()\nwith out:\n    print(1)"), "Output widget"),
    (lambda nb: nb["cells"][4].update(source="out = widgets.Output()\ndef f():\n    with out:\n        print(1)\nf()"),
     "Output widget"),
])
def test_checks_catch_problems(mutate, expected):
    nb = _good_notebook()
    mutate(nb)
    problems = _all_problems(nb)
    assert any(expected in p for p in problems), f"expected a problem containing {expected!r}, got {problems}"


def test_images_are_not_searched_for_paths():
    """Base64 PNG data may contain '/tmp/' by chance; only text outputs are checked."""
    nb = _good_notebook()
    nb["cells"][4]["outputs"].append({"output_type": "display_data", "metadata": {},
                                      "data": {"image/png": "iVBORw0KGgo/tmp/AAAA", "text/plain": "<Figure>"}})
    assert path_problems(nb) == []


def test_size_limit():
    assert size_problems(_good_notebook(), MAX_BYTES + 1)
    assert not size_problems(_good_notebook(), MAX_BYTES)


def test_the_makefile_registers_the_kernel_the_notebooks_name():
    makefile = (Path(__file__).resolve().parent.parent / "Makefile").read_text()
    assert f"KERNEL := {KERNEL}" in makefile and "--name $(KERNEL)" in makefile

"""``csnap_lib.exercises``: verdicts without answers, student copies without solutions."""

from pathlib import Path

import nbformat
import pytest

from csnap_lib import exercises


@pytest.fixture(autouse=True)
def _as_a_student(monkeypatch):
    """These tests check what a student sees; ``make test`` sets CSNAP_EXPECT_SOLVED=1 for the notebooks."""
    monkeypatch.delenv(exercises.EXPECT_ENV, raising=False)


@exercises.exercise("99.1", "a square", "multiply the number by itself")
def _square(answer):
    return answer == 49


@exercises.exercise("99.2", "a doubling function", "return twice the input", takes="function")
def _double(fn):
    return all(fn(x) == 2 * x for x in range(5))


def test_verdicts(capsys):
    assert exercises.check("99.1", 49) is True
    assert exercises.check("99.1", lambda: 49) is True  # a function is called first
    assert exercises.check("99.1", 48) is False
    assert exercises.check("99.1", None) is False
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "exercise 99.1 (a square): correct"
    assert out[2] == "exercise 99.1 (a square): not quite. Hint: multiply the number by itself"
    assert out[3] == "exercise 99.1 (a square): not attempted"
    assert "49" not in out[2]  # the hint does not give the answer away


def test_stubs_and_bugs_do_not_stop_the_notebook(capsys):
    def stub(x=None):
        raise NotImplementedError("exercise 99.2: write your code here")

    assert exercises.check("99.2", stub) is False
    assert exercises.check("99.2", lambda x: x / 0) is False
    assert exercises.check("99.2", lambda x: x + x) is True
    out = capsys.readouterr().out.splitlines()
    assert out[0].endswith("not attempted")
    assert "your code raised ZeroDivisionError" in out[1] and "Hint: return twice the input" in out[1]
    with pytest.raises(KeyError, match="no exercise"):
        exercises.check("99.9", 1)
    with pytest.raises(ValueError):
        exercises.exercise("99.3", "x", "y", takes="both")


def test_the_tests_of_the_solutions_insist(monkeypatch):
    monkeypatch.setenv(exercises.EXPECT_ENV, "1")
    assert exercises.check("99.1", 49)
    with pytest.raises(exercises.ExerciseNotSolved, match="not quite"):
        exercises.check("99.1", 50)
    assert exercises.check("99.1", None) is False  # a student copy's stub still runs on


def _notebook():
    nb = nbformat.v4.new_notebook()
    solution = nbformat.v4.new_code_cell(
        "def double(x):\n    ### BEGIN SOLUTION\n    return 2 * x\n    ### END SOLUTION\n\n\n"
        "exercises.check(\"99.2\", double)", metadata={"csnap_exercise": "99.2", "jupyter": {"source_hidden": True}})
    solution.outputs = [nbformat.v4.new_output("stream", text="exercise 99.2 (a doubling function): correct\n")]
    other = nbformat.v4.new_code_cell("x = 1")
    other.outputs = [nbformat.v4.new_output("stream", text="kept\n")]
    nb.cells = [nbformat.v4.new_markdown_cell("# 99 · Test"), other, solution]
    nb.metadata["kernelspec"] = {"name": "python3", "language": "python", "display_name": "Python 3"}
    return nb


def test_a_student_copy_has_stubs_and_no_solutions(tmp_path):
    path = tmp_path / "99_test.ipynb"
    nbformat.write(_notebook(), path)
    (out,) = exercises.write_student_copies([path], tmp_path / "student")
    nb = nbformat.read(out, 4)
    cell = nb.cells[2]
    assert exercises.BEGIN not in cell.source and "return 2 * x" not in cell.source
    assert 'raise NotImplementedError("exercise 99.2: write your code here")' in cell.source
    assert cell.source.startswith("def double(x):\n    raise") and cell.outputs == []
    assert "jupyter" not in cell.metadata  # the stub is shown, not collapsed
    assert nb.cells[1].outputs[0]["text"] == "kept\n"  # the rest stays as committed
    namespace = {"exercises": exercises}
    exec(cell.source, namespace)  # the stub runs and reports "not attempted"
    assert not list(tmp_path.glob("student/*.tmp"))


NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("[0-9][0-9]_*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_the_student_copy_of_each_notebook_holds_no_solution(path, tmp_path):
    (out,) = exercises.write_student_copies([path], tmp_path)
    committed, student = nbformat.read(path, 4), nbformat.read(out, 4)
    assert len(committed.cells) == len(student.cells)
    stubs = 0
    for a, b in zip(committed.cells, student.cells):
        assert exercises.BEGIN not in b.source and exercises.END not in b.source
        if exercises.BEGIN in a.source:
            solution = a.source.split(exercises.BEGIN, 1)[1].split(exercises.END, 1)[0]
            lines = {ln.strip() for ln in solution.splitlines() if len(ln.strip()) > 6 and not ln.strip().startswith("#")}
            assert not [ln for ln in lines if ln in b.source], f"{path.name}: solution code left in the copy"
            assert "raise NotImplementedError(\"exercise" in b.source and b.outputs == []
            stubs += 1
        else:
            assert a.source == b.source
    assert stubs >= 2, f"{path.name}: {stubs} exercises stubbed, at least 2 expected"


def test_the_student_command_refuses_a_file_as_its_folder(tmp_path):
    import subprocess
    import sys

    (tmp_path / "x").write_text("a file")
    done = subprocess.run([sys.executable, "-m", "csnap_lib.exercises", "student", "--out", str(tmp_path / "x")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "is a file" in done.stderr and "Traceback" not in done.stderr

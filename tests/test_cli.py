"""The command-line tools: user errors are one line ``error: ...`` with exit status 2, arguments are checked
before any work, evaluation never trains, and nothing is written inside the package."""

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from csnap_lib import __main__ as csnap_main
from csnap_lib import cli, dataset, evaluate, paths, weights
from csnap_lib.config import preset
from csnap_lib.train import cli as train_cli

SAMPLE = paths.sample_dir() / "course_test_00000.npz"
ROOT = Path(__file__).resolve().parent.parent


def _run(main, argv, capsys):
    """``cli.run_cli(main, argv)`` -> (status, stdout, stderr); argparse usage errors give status 2 too."""
    try:
        status = cli.run_cli(main, argv)
    except SystemExit as exc:
        status = exc.code
    out, err = capsys.readouterr()
    return status, out, err


def _one_line_error(err: str, *words) -> bool:
    lines = [line for line in err.splitlines() if line.strip()]
    return (len(lines) >= 1 and "error: " in lines[-1] and "Traceback" not in err
            and all(w in lines[-1] for w in words))


def test_a_user_error_is_one_line_and_a_programming_error_keeps_its_traceback(capsys):
    def bad_input(argv):
        raise dataset.SceneFileError("x.npz: cannot be read\n(truncated)")

    status, _, err = _run(bad_input, [], capsys)
    assert status == 2 and err == "error: x.npz: cannot be read (truncated)\n"

    def bug(argv):
        raise KeyError("a bug")

    with pytest.raises(KeyError):
        cli.run_cli(bug, [])


@pytest.mark.parametrize("argv, words", [
    (["--n", "-3"], ["--n", "-3"]),
    (["--shard", "3/2"], ["--shard", "1 <= K <= N"]),
    (["--shard", "two"], ["--shard", "K/N"]),
    (["--workers", "0"], ["--workers"]),
])
def test_generate_arguments_are_usage_errors(argv, words, capsys, tmp_data_root):
    status, _, err = _run(dataset.main, ["generate", "--preset", "tiny", "--split", "test", *argv], capsys)
    assert status == 2 and _one_line_error(err, *words) and "usage:" in err
    assert not tmp_data_root.exists()  # nothing generated


def test_generate_into_an_existing_file_is_a_usage_error(tmp_path, capsys, tmp_data_root):
    f = tmp_path / "taken"
    f.write_text("x")
    status, _, err = _run(dataset.main, ["generate", "--preset", "tiny", "--split", "test", "--out", str(f)], capsys)
    assert status == 2 and _one_line_error(err, "is a file")


@pytest.mark.parametrize("argv, word", [(["--epochs", "0"], "--epochs"), (["--max-steps", "-1"], "--max-steps"),
                                        (["--threads", "0"], "--threads"), (["--quick-eval", "-2"], "--quick-eval")])
def test_train_arguments_are_checked_before_any_work(argv, word, capsys, tmp_data_root):
    status, _, err = _run(train_cli.main, ["--preset", "tiny", *argv], capsys)
    assert status == 2 and _one_line_error(err, word)
    assert not tmp_data_root.exists()  # no untrained network saved as the cached weights


def test_bench_threads_is_checked(capsys):
    from csnap_lib import bench

    status, _, err = _run(bench.main, ["--threads", "0"], capsys)
    assert status == 2 and _one_line_error(err, "--threads")


@pytest.mark.parametrize("scene, words", [
    ("missing.npz", ["missing.npz", "no such scene file"]),
    (".", ["is a folder"]),
])
def test_demo_on_a_missing_file_or_a_folder_is_one_line(scene, words, tmp_path, capsys):
    scene = tmp_path / scene
    status, _, err = _run(csnap_main.main, ["demo", str(scene), "--out", str(tmp_path / "r.png")], capsys)
    assert status == 2 and _one_line_error(err, *words)


def test_demo_on_a_corrupt_file_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    status, _, err = _run(csnap_main.main, ["demo", str(bad), "--out", str(tmp_path / "r.png")], capsys)
    assert status == 2 and _one_line_error(err, "cannot be read")


@pytest.mark.parametrize("out, words", [
    ("folder", ["is a folder"]),
    ("afile/r.png", ["is a file, not a folder"]),
    ("r.xyz", ["unknown file type", ".png"]),
])
def test_demo_output_paths_are_checked_before_the_model_loads(out, words, tmp_path, capsys, monkeypatch):
    (tmp_path / "folder").mkdir()
    (tmp_path / "afile").write_text("x")
    monkeypatch.setattr(csnap_main, "demo", lambda *a, **k: pytest.fail("the model ran"))
    status, _, err = _run(csnap_main.main, ["demo", str(SAMPLE), "--out", str(tmp_path / out)], capsys)
    assert status == 2 and _one_line_error(err, *words)


def test_demo_without_weights_is_one_line(tmp_path, capsys, tmp_data_root):
    status, _, err = _run(csnap_main.main, ["demo", str(SAMPLE), "--out", str(tmp_path / "r.png"),
                                            "--preset", "tiny"], capsys)
    assert status == 2 and _one_line_error(err, "no trained weights", "python -m csnap_lib.train --preset tiny")
    assert not (tmp_path / "r.png").exists()


def test_weights_missing_names_the_missing_files(tmp_data_root):
    cfg = preset("tiny")
    assert weights.missing_kinds(cfg) == ["ae", "net"]
    assert weights.missing_kinds(cfg, ("ae",)) == ["ae"]
    with pytest.raises(cli.UserError, match="python -m csnap_lib.train --preset tiny"):
        weights.require(cfg)


@pytest.mark.parametrize("only", [["autoencoder"], ["centersnap"], []])
def test_evaluate_without_weights_stops_before_any_section_and_trains_nothing(only, capsys, tmp_data_root):
    status, out, err = _run(evaluate.main, ["--preset", "tiny", *(["--only", *only] if only else []),
                                            "--json", str(tmp_data_root.parent / "r.json")], capsys)
    assert status == 2 and _one_line_error(err, "no trained weights", "evaluation does not train")
    assert not tmp_data_root.exists() and not (tmp_data_root.parent / "r.json").exists()


def test_evaluate_writes_each_section_to_json_as_it_completes(tmp_path, capsys, monkeypatch):
    def second(cfg, split, out_dir=None, **kwargs):
        raise cli.UserError("the second section failed")

    monkeypatch.setattr(evaluate, "_require_weights", lambda *a, **k: None)
    monkeypatch.setattr(evaluate, "evaluate_autoencoder", lambda cfg, split: {"value": 1})
    monkeypatch.setattr(evaluate, "evaluate_network", second)
    path = tmp_path / "r.json"
    status, _, err = _run(evaluate.main, ["--preset", "tiny", "--only", "autoencoder", "centersnap", "--json",
                                          str(path)], capsys)
    assert status == 2 and _one_line_error(err, "the second section failed")
    assert json.loads(path.read_text()) == {"autoencoder": {"value": 1}}


@pytest.mark.parametrize("content, words", [("[1, 2]", ["JSON list"]), ("{oops", ["not valid JSON"])])
def test_evaluate_checks_the_json_file_before_any_section(content, words, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(evaluate, "_require_weights", lambda *a, **k: None)
    monkeypatch.setattr(evaluate, "evaluate_autoencoder", lambda *a, **k: pytest.fail("a section ran"))
    path = tmp_path / "r.json"
    path.write_text(content)
    status, _, err = _run(evaluate.main, ["--preset", "tiny", "--only", "autoencoder", "--json", str(path)], capsys)
    assert status == 2 and _one_line_error(err, "--json", *words)


def test_evaluation_figures_go_under_the_data_root(tmp_data_root):
    assert evaluate.default_out_dir(preset("tiny"), "test") == tmp_data_root.resolve() / "results" / "tiny_test"


def test_the_data_root_is_data_small_in_a_checkout_and_a_user_folder_when_installed(tmp_path, monkeypatch):
    import platformdirs

    monkeypatch.delenv("CSNAP_DATA", raising=False)
    assert paths.data_root() == ROOT / "data_small"  # this checkout
    site = tmp_path / "site-packages"  # an installed package: no pyproject.toml, no data_small beside it
    (site / "csnap_lib").mkdir(parents=True)
    monkeypatch.setattr(paths, "REPO_ROOT", site)
    root = paths.data_root()
    assert root == platformdirs.user_data_path("csnap", appauthor=False)
    assert not root.is_relative_to(site)
    monkeypatch.setenv("CSNAP_DATA", str(tmp_path / "mine"))
    assert paths.data_root() == (tmp_path / "mine").resolve()


def test_csnap_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as info:
        csnap_main.main(["--help"], prog="csnap")
    out = capsys.readouterr().out
    assert info.value.code == 0 and all(c in out for c in ("demo", "generate", "train", "evaluate", "bench"))
    status, _, err = _run(lambda argv: csnap_main.main(argv, prog="csnap"), ["generate", "--preset", "tiny",
                                                                            "--split", "test", "--n", "-3"], capsys)
    assert status == 2 and "usage: csnap generate" in err and _one_line_error(err, "--n")


def test_pyproject_declares_a_package_like_the_ecosystem_expects():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert meta["requires-python"] == ">=3.11"
    assert meta["scripts"]["csnap"] == "csnap_lib.__main__:cli"
    names = {d.split(">")[0].split("=")[0].strip().lower() for d in meta["dependencies"]}
    assert {"torch", "numpy", "scipy", "matplotlib", "trimesh", "pyrender", "platformdirs"} <= names


def test_python_m_entry_points_give_one_line_errors():
    done = subprocess.run([sys.executable, "-m", "csnap_lib.dataset", "generate", "--preset", "tiny", "--split",
                           "test", "--shard", "3/2"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "Traceback" not in done.stderr and "1 <= K <= N" in done.stderr
    done = subprocess.run([sys.executable, "-m", "csnap_lib", "demo", "missing.npz"], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 2 and done.stderr.strip().splitlines() == ["error: missing.npz: no such scene file"]

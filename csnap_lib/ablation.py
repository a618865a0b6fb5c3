"""The paper's ablation (Table III) on the course data: which inputs and which loss terms matter (notebook 07).

Each row trains the network from scratch with the same short budget and scores it on the test split with the
published-IoU NOCS metrics and the Chamfer distance, direct (no refinement: the refinement reads the depth,
which the RGB row must not see). The rows that apply to generated data (:data:`ROWS`):

* ``rgb``: the colour image only (``NetConfig.inputs="rgb"``), with the auxiliary depth loss;
* ``depth``: the depth image only;
* ``rgbd_no_daux``: both images, without the auxiliary depth loss (``lambda_depth=0``);
* ``rgbd``: both images and every loss term, the course's network at the short budget.

Run it with ``python -m csnap_lib.ablation --preset course --epochs 2 --json results/ablation_course.json``.
A row whose weights exist is not trained again, and an interrupted training resumes from its checkpoint;
the JSON is rewritten after every row. :func:`ablation_table` prints it next to the paper's rows. The course
ships its own run's JSON beside the shipped weights (:func:`shipped_path`), so notebook 07 shows it without
training.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from . import weights
from .config import Config, preset
from .evaluate import evaluate_network
from .inference import Predictor
from .paths import data_root, shipped_weights_dir
from .train.network import train_network
from .utils import atomic_write, cpu_info

ROWS = {  # name -> (input, auxiliary depth loss, NetConfig changes)
    "rgb": ("RGB", True, {"inputs": "rgb"}),
    "depth": ("Depth", True, {"inputs": "depth"}),
    "rgbd_no_daux": ("RGB-D", False, {"lambda_depth": 0.0}),
    "rgbd": ("RGB-D", True, {}),
}
FIGURES = ("iou25", "iou50", "5deg10cm", "10deg10cm", "5deg5cm")  # the paper's Table III columns, then 5deg5cm
PAPER_FIGURES = FIGURES[:4]  # the figures the paper's Table III reports
PAPER_ROWS = {  # Table III rows 4-7 (NOCS Real-test, CAMERA-train then REAL-train fine-tuning); CD in 1e-2
    "rgb": {"cd": 0.20, "iou25": 63.7, "iou50": 31.5, "5deg10cm": 8.3, "10deg10cm": 30.1},
    "depth": {"cd": 0.15, "iou25": 74.2, "iou50": 66.7, "5deg10cm": 30.2, "10deg10cm": 63.2},
    "rgbd_no_daux": {"cd": 0.17, "iou25": 82.3, "iou50": 78.3, "5deg10cm": 30.8, "10deg10cm": 68.3},
    "rgbd": {"cd": 0.15, "iou25": 83.5, "iou50": 80.2, "5deg10cm": 31.6, "10deg10cm": 70.9},
}


def row_config(cfg: Config, row: str, epochs: int) -> Config:
    """``cfg`` with the network changes of ``row`` (a key of :data:`ROWS`) and ``epochs`` of training.

    Early stopping is off (``patience = epochs``) and there is no folded fine-tuning (``finetune_steps = 0``),
    so every row gets the same number of steps, as when the shipped table was measured.
    """
    if row not in ROWS:
        raise ValueError(f"row must be one of {list(ROWS)}, got {row!r}")
    if int(epochs) < 1:
        raise ValueError(f"epochs must be at least 1, got {epochs!r}")
    return cfg.replace(net={"epochs": int(epochs), "patience": int(epochs), "finetune_steps": 0, **ROWS[row][2]})


def run_row(cfg: Config, row: str, epochs: int, progress: bool = True, max_steps: int | None = None,
            max_scenes: int | None = None) -> dict:
    """Train (or load) ``row``'s network and score it on the test split; returns the row's JSON entry.

    The entry holds the input, whether the depth loss was on, the training ``steps``, ``train_s`` and
    ``s_per_step`` (from the training history, so a loaded row keeps its own times), the ``direct`` NOCS
    figures (percent), the canonical ``chamfer`` (mean over matched objects) and ``network_ms``.
    ``max_steps`` caps the steps per epoch and ``max_scenes`` the test scenes (tests and demos).
    """
    c = row_config(cfg, row, epochs)
    path = weights.trained_path(c, "net")
    if max_steps is not None:  # a capped run is not the row's real network: keep it out of the cache's name
        path = path.with_name(f"{path.stem}.max{int(max_steps)}.pt")
    if not path.exists():
        train_network(c, max_steps=max_steps, progress=progress, weights_path=path,
                      checkpoint_path=path.with_suffix(".ck"))
    model, payload = weights.load_network(path, c)
    history = payload["history"]
    steps, train_s = int(history["step"][-1]), float(history["time_s"][-1])
    predictor = Predictor(model, weights.load(c, "ae")[0], c, precision="fp32", score="heatmap")  # the paper's ranking
    out = evaluate_network(c, "test", progress=progress, refine_poses=False, predictor=predictor,
                           max_scenes=max_scenes, out_dir=data_root() / "results" / f"ablation_{cfg.data_folder}_{row}")
    inputs, daux, _ = ROWS[row]
    return {"input": inputs, "depth_loss": daux, "steps": steps, "train_s": round(train_s, 1),
            "s_per_step": round(train_s / max(steps, 1), 3),
            "direct": {k: out["direct"][k] for k in FIGURES},
            "chamfer": out["reconstruction"]["chamfer_mean"],
            "network_ms": round(out["timing"]["network_ms_mean"], 1)}


def run_ablation(cfg: Config, epochs: int = 2, rows=None, json_path=None, progress: bool = True,
                 max_steps: int | None = None, max_scenes: int | None = None) -> dict:
    """Every row of ``rows`` (default: all of :data:`ROWS`) with the same budget; returns the ablation dict.

    ``{"preset", "epochs", "batch_size", "cpu", "torch_threads", "rows": {row: run_row(...)}}``. With ``json_path`` the
    dict is written (atomically) after each row, so an interrupted run keeps the rows it finished.
    """
    rows = list(ROWS) if rows is None else list(rows)
    for row in rows:
        row_config(cfg, row, epochs)  # bad names fail before any training
    result = {"preset": cfg.name, "epochs": int(epochs), "batch_size": cfg.net.batch_size,
              "cpu": cpu_info(), "torch_threads": torch.get_num_threads(), "rows": {}}
    for row in rows:
        t0 = time.perf_counter()
        result["rows"][row] = run_row(cfg, row, epochs, progress, max_steps, max_scenes)
        if progress:
            print(f"{row}: {result['rows'][row]['direct']} ({time.perf_counter() - t0:.0f} s)", flush=True)
        if json_path is not None:
            with atomic_write(Path(json_path), "w") as f:
                json.dump(result, f, indent=1)
    return result


FIGURE_NAMES = {"iou25": "IOU25", "iou50": "IOU50", "5deg10cm": "5°10cm", "10deg10cm": "10°10cm", "5deg5cm": "5°5cm"}


def ablation_table(result: dict) -> str:
    """A markdown table of ``result`` (:func:`run_ablation`) in the paper's row order (:data:`ROWS`), the paper's
    Table III row under each of ours; the Chamfer distance (CD) in units of 1e-2, as the paper gives it."""
    head = ["run", "input", "D-Aux", "CD (1e-2)", *(FIGURE_NAMES[k] for k in FIGURES)]
    lines = ["| " + " | ".join(head) + " |", "|---|---|---|" + "---:|" * (len(head) - 3)]
    for row in [r for r in ROWS if r in result["rows"]]:
        r, p = result["rows"][row], PAPER_ROWS[row]
        cd = "-" if r["chamfer"] is None else f"{100 * r['chamfer']:.2f}"
        daux = "yes" if r["depth_loss"] else "no"
        lines.append(f"| ours | {r['input']} | {daux} | {cd} | " + " | ".join(f"{r['direct'][k]:.1f}" for k in FIGURES)
                     + " |")
        lines.append(f"| paper | {r['input']} | {daux} | {p['cd']:.2f} | "
                     + " | ".join(f"{p[k]:.1f}" if k in p else "-" for k in FIGURES) + " |")
    return "\n".join(lines)


def shipped_path(preset_name: str = "course") -> Path:
    """``data_small/weights/ablation_<preset>.json``: the course's own ablation run, shipped (notebook 07)."""
    return shipped_weights_dir() / f"ablation_{preset_name}.json"


def load_result(path=None) -> dict:
    """An ablation JSON (default: the shipped course run, :func:`shipped_path`) as a dict; a
    ``FileNotFoundError`` says how to make one."""
    path = Path(path) if path is not None else shipped_path()
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: run python -m csnap_lib.ablation --json {path}")
    return json.loads(path.read_text())


def ranking(result: dict, figure: str) -> tuple[list, list]:
    """The rows of ``result`` from best to worst by ``figure`` (one of :data:`PAPER_FIGURES`): ``(ours, paper's)``,
    two lists of row names, to compare the orderings."""
    if figure not in PAPER_FIGURES:
        raise ValueError(f"figure must be one of {PAPER_FIGURES} (the paper's columns), got {figure!r}")
    rows = list(result["rows"])
    ours = sorted(rows, key=lambda r: -result["rows"][r]["direct"][figure])
    paper = sorted(rows, key=lambda r: -PAPER_ROWS[r][figure])
    return ours, paper


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m csnap_lib.ablation", description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="course", help="configuration preset (default: course)")
    ap.add_argument("--epochs", type=int, default=2, help="training epochs of every row (default: 2)")
    ap.add_argument("--rows", nargs="+", choices=list(ROWS), default=None, help="rows to run (default: all)")
    ap.add_argument("--json", default=None, help="write the results to this JSON file")
    ap.add_argument("--max-steps", type=int, default=None, help="cap the steps per epoch (smoke runs)")
    ap.add_argument("--max-scenes", type=int, default=None, help="cap the test scenes (smoke runs)")
    args = ap.parse_args(argv)
    result = run_ablation(preset(args.preset), args.epochs, args.rows, args.json, max_steps=args.max_steps,
                          max_scenes=args.max_scenes)
    print(ablation_table(result))


if __name__ == "__main__":
    main()

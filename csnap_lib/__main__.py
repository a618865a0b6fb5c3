"""Command-line entry point: ``python -m csnap_lib demo SCENE.npz --out result.png`` (notebook 08).

Runs the trained network on one scene file (the committed samples live in ``data_small/sample/``) and
writes a figure with the predicted boxes over the image, the ground truth dashed, the heatmap, and the
reconstructed point clouds from two viewpoints. Needs cached weights: ``make weights`` (course preset) or
``python -m csnap_lib.train --preset tiny``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from .cli import UserError, figure_suffixes, output_file_problem, run_cli, unit_float
from .config import preset


def demo(scene_path, out, preset_name: str | None = None, threshold: float | None = None) -> list:
    """Predict on one scene file, save the figure to ``out`` and return the detections."""
    # Local imports: the Agg backend must be chosen before pyplot (and the viz modules, which import it) is
    # imported, and the dispatcher loads torch and the renderer only for the command that runs.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from . import dataset, inference, weights
    from .viz import images as vimg
    from .viz import maps as vmaps
    from .viz import scene3d

    problem = output_file_problem(out, figure_suffixes())
    if problem:
        raise UserError(problem)
    if Path(scene_path).is_dir():
        raise UserError(f"{scene_path} is a folder; expected a scene .npz file")
    scene = dataset.load_scene(scene_path)
    h, w = scene["depth"].shape
    if preset_name is None:  # the preset whose resolution matches the scene, else the default one
        preset_name = next((n for n in ("course", "tiny", "paper") if preset(n).image_size == (h, w)), None)
    cfg = preset(preset_name)
    weights.require(cfg)
    predictor = inference.Predictor.from_cache(cfg, threshold=threshold)
    dets = predictor(scene["rgb"], scene["depth"], scene["K"])
    maps = predictor.maps(*inference.check_rgbd(scene["rgb"], scene["depth"], scene["K"])[:2]) \
        if (h, w) == cfg.image_size else None
    fig = plt.figure(figsize=(15, 8))
    ax1 = fig.add_subplot(2, 2, 1)
    vimg.draw_predictions(scene["rgb"], dets, scene["K"], scene=scene, ax=ax1,
                          title=f"{len(dets)} detections (solid) vs. ground truth (dashed)")
    ax2 = fig.add_subplot(2, 2, 2)
    if maps is not None:
        vmaps.heatmap_overlay(ax2, scene["rgb"], maps["heatmap"][0, 0].cpu().numpy(), title="predicted heatmap")
    scene3d.plot_reconstruction(dets, scene=scene, fig=fig, positions=(3, 4))
    fig.suptitle(f"{Path(scene_path).name}: network {predictor.timings['network_ms']:.0f} ms + reconstruction "
                 f"{predictor.timings['reconstruction_ms']:.0f} ms (preset {cfg.name})")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80, bbox_inches="tight")
    plt.close(fig)
    return dets


def demo_main(argv=None, prog: str = "python -m csnap_lib demo") -> int:
    """``demo SCENE.npz [--out PATH] [--preset NAME] [--threshold T]``: predict and save the figure."""
    d = argparse.ArgumentParser(prog=prog, description="predict on one scene file and save a figure")
    d.add_argument("scene", type=Path, help="a scene .npz (e.g. data_small/sample/course_test_00000.npz)")
    d.add_argument("--out", type=Path, default=Path("result.png"), help="output image (default result.png)")
    d.add_argument("--preset", choices=["tiny", "course", "paper"], help="weights to use (default: by image size)")
    d.add_argument("--threshold", type=unit_float, help="heatmap peak threshold (default: the preset's)")
    args = d.parse_args(argv)
    problem = output_file_problem(args.out, figure_suffixes())
    if problem:
        d.error(problem)
    dets = demo(args.scene, args.out, args.preset, args.threshold)
    for det in dets:
        print(f"{det.class_name:>7s}  score {det.score:.2f}  t = {det.t.round(3).tolist()} m  s = {det.s:.3f} m")
    print(f"wrote {args.out}")
    return 0


def _run(module: str, argv, prog: str, first=()):
    """``csnap_lib.<module>.main([*first, *argv], prog=prog)``, imported only when the command runs."""
    return importlib.import_module(f"csnap_lib.{module}").main([*first, *argv], prog=prog)


COMMANDS = {
    "demo": ("predict on one scene file and save a figure", demo_main),
    "generate": ("generate (or resume) a split of scenes", lambda a, p: _run("dataset", a, p.rsplit(" ", 1)[0], ["generate"])),
    "train": ("train and cache the models of a preset", lambda a, p: _run("train.cli", a, p)),
    "evaluate": ("evaluate trained models on held-out data", lambda a, p: _run("evaluate", a, p)),
    "bench": ("time the main pieces", lambda a, p: _run("bench", a, p)),
}
"""``csnap COMMAND``: name -> (help, ``fn(argv, prog)``)."""


def main(argv=None, prog: str = "python -m csnap_lib") -> int:
    """``COMMAND ARGS...``: the course's command-line tools (``demo``, ``generate``, ``train``, ``evaluate``, ``bench``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = COMMANDS
    parser = argparse.ArgumentParser(prog=prog, description="CenterSnap course tools",
                                     epilog=f"`{prog} COMMAND --help` describes each command")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (text, _) in commands.items():
        sub.add_parser(name, help=text, add_help=False)
    if not argv or argv[0] not in commands:
        parser.parse_args(argv)  # the usage, --help, or a usage error naming the unknown command
    status = commands[argv[0]][1](argv[1:], f"{prog} {argv[0]}")
    return status if isinstance(status, int) else 0


def cli() -> int:
    """The ``csnap`` console script."""
    return run_cli(lambda argv: main(argv, prog="csnap"))


if __name__ == "__main__":
    sys.exit(run_cli(main))

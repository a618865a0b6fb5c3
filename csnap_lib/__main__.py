"""Command-line entry point: ``python -m csnap_lib demo SCENE.npz --out result.png`` (notebook 08).

Runs the trained network on one scene file (the committed samples live in ``data_small/sample/``) and
writes a figure with the predicted boxes over the image, the ground truth dashed, the heatmap, and the
reconstructed point clouds from two viewpoints. Needs cached weights: ``make weights`` (course preset) or
``python -m csnap_lib.train --preset tiny``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def demo(scene_path, out, preset_name: str | None = None, threshold: float | None = None) -> list:
    """Predict on one scene file, save the figure to ``out`` and return the detections."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from csnap_lib import dataset, inference
    from csnap_lib.config import preset
    from csnap_lib.viz import images as vimg
    from csnap_lib.viz import maps as vmaps
    from csnap_lib.viz import scene3d

    scene = dataset.load_scene(scene_path)
    h, w = scene["depth"].shape
    if preset_name is None:  # the preset whose resolution matches the scene, else the default one
        preset_name = next((n for n in ("course", "tiny", "paper") if preset(n).image_size == (h, w)), None)
    cfg = preset(preset_name)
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m csnap_lib", description="CenterSnap course tools")
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="predict on one scene file and save a figure")
    d.add_argument("scene", type=Path, help="a scene .npz (e.g. data_small/sample/course_test_00000.npz)")
    d.add_argument("--out", type=Path, default=Path("result.png"), help="output image (default result.png)")
    d.add_argument("--preset", choices=["tiny", "course", "paper"], help="weights to use (default: by image size)")
    d.add_argument("--threshold", type=float, help="heatmap peak threshold (default: the preset's)")
    args = parser.parse_args(argv)
    try:
        dets = demo(args.scene, args.out, args.preset, args.threshold)
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for det in dets:
        print(f"{det.class_name:>7s}  score {det.score:.2f}  t = {det.t.round(3).tolist()} m  s = {det.s:.3f} m")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

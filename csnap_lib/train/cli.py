"""The command line of the trainings: ``python -m csnap_lib.train --preset course`` (``make weights``).

It trains every selected model of a preset and then checks the network on the test split with
``evaluate.quick_evaluation``: the command sits above the library it drives (it imports ``evaluate`` and
``inference``; no library module imports it).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import time
from pathlib import Path

import torch

from .. import dataset, weights
from ..cli import non_negative_int, positive_int
from ..config import PRESET_NAMES, preset
from ..evaluate import quick_evaluation
from ..inference import Predictor
from ..paths import ensure_dir, split_dir
from . import train_or_load
from .network import distributed_context


def parameter_checksum(model: torch.nn.Module) -> str:
    """A hash of every parameter's bytes: equal on all data-parallel ranks when they stay in sync."""
    h = hashlib.sha256()
    for name, p in sorted(model.state_dict().items()):
        if p.is_floating_point() and "running" not in name:  # BatchNorm statistics are per rank
            h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def main(argv=None, prog: str = "python -m csnap_lib.train") -> None:
    """Train and cache every selected model of a preset (``make weights`` calls this).

    Under ``torchrun --nproc_per_node N`` the network trains data-parallel (each rank on its shard of the
    scenes); the auto-encoder is small and trains on rank 0 before the others start.
    """
    parser = argparse.ArgumentParser(prog=prog, description="Train and cache the models of a preset")
    parser.add_argument("--preset", default=None, choices=PRESET_NAMES, help="tiny, course or paper (default: CSNAP_FAST decides)")
    parser.add_argument("--only", nargs="+", choices=weights.KINDS, help="models to train (default: all)")
    parser.add_argument("--force", action="store_true", help="retrain even when cached weights exist")
    parser.add_argument("--threads", type=positive_int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--epochs", type=positive_int, help="network epochs (default: the preset's)")
    parser.add_argument("--max-steps", type=positive_int, help="cap the network's optimiser steps per epoch (short runs)")
    parser.add_argument("--camera-distance", type=float, nargs=2, metavar=("LOW", "HIGH"),
                        help="draw the training cameras this far (m) from the table centre (default: the preset's)")
    parser.add_argument("--camera-elevation", type=float, nargs=2, metavar=("LOW", "HIGH"),
                        help="draw the training cameras this high above the table (degrees; default: the preset's)")
    parser.add_argument("--focal-scale", type=float, metavar="F",
                        help="the cameras' focal length over the course camera's (default 1; 2: the paper's pixels "
                             "per object at 320x240)")
    parser.add_argument("--layout-scale", type=float, metavar="S",
                        help="the radius of the area the objects stand in, over the default (default 1)")
    parser.add_argument("--sync-report", type=Path,
                        help="write each rank's parameter checksum to DIR/rank<R>.txt (checks data-parallel sync)")
    parser.add_argument("--quick-eval", type=non_negative_int, default=None, metavar="N",
                        help="after training, evaluate on N test scenes (default: all of the preset's test split; 0: skip)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = preset(args.preset)
    if args.epochs is not None:
        cfg = cfg.replace(net={"epochs": args.epochs})
    given = (("camera_distance_m", args.camera_distance), ("camera_elevation_deg", args.camera_elevation),
             ("focal_scale", args.focal_scale), ("layout_scale", args.layout_scale))
    band = {k: tuple(v) if isinstance(v, list) else v for k, v in given if v is not None}
    if band:  # other cameras or another layout: their own scenes and network (config.Config.data_folder)
        try:
            cfg = cfg.replace(data=band)
        except ValueError as exc:
            parser.error(str(exc))
    os.environ[weights.CHOICE_ENV] = "trained"  # this command trains your own weights; the shipped ones stay
    rank, world = distributed_context()
    names = args.only or list(weights.KINDS)
    if "net" in names and "ae" not in names and weights.find(cfg, "ae") is None:
        names = ["ae", *names]  # the network learns the auto-encoder's codes
    for name in names:
        t0 = time.perf_counter()
        if name == "net":
            kwargs = {"max_steps": args.max_steps} if args.max_steps else {}
            model = train_or_load(cfg, name, force=args.force, allow_training=True, **kwargs)
        else:
            if rank == 0:
                train_or_load(cfg, name, force=args.force, allow_training=True)
            if world > 1:
                torch.distributed.barrier()
            continue
        if rank == 0:
            where = getattr(model, "weights_file", None)
            print(f"{name}: ready for preset {cfg.name!r} in {time.perf_counter() - t0:.1f} s"
                  + (f" ({model.weights_source} weights: {where})" if where else ""), flush=True)
        if args.sync_report is not None:
            ensure_dir(args.sync_report)
            (args.sync_report / f"rank{rank}.txt").write_text(parameter_checksum(model) + "\n")
    if "net" in names and rank == 0 and args.quick_eval != 0:
        test_dir = dataset.ensure_split(cfg, "test")
        files = sorted(test_dir.glob("scene_*.npz"))[: args.quick_eval or None]
        res = quick_evaluation(Predictor.from_cache(cfg), [dataset.load_scene(f) for f in files])
        print(f"quick evaluation on {res['scenes']} novel test scenes ({split_dir(cfg, 'test').name} split): "
              f"recall {100 * res['recall']:.1f}%, precision {100 * res['precision']:.1f}%, rotation error "
              f"{res['rot_err_deg_mean']:.1f} deg (median {res['rot_err_deg_median']:.1f}), translation error "
              f"{res['trans_err_cm_mean']:.1f} cm, scale error {res['scale_err_pct_mean']:.1f}%", flush=True)
    if world > 1:
        torch.distributed.destroy_process_group()

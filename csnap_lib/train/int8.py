"""int8 weights fine-tuned for the int8 rounding: ``python -m csnap_lib.train.int8 {finetune,ship}`` (notebook 08).

``quantize.int8_model`` calibrates a float network for int8, and the rounding costs points after the
refinement. :func:`finetune` runs a short quantization-aware training instead: the training loss through the
int8 rounding, so that the weights learn to live with it. Its file holds the converted int8 core, keyed by
the float weights it started from (``quantize.weights_key``); ``int8_model`` loads it instead of
calibrating. :func:`ship` puts it beside the shipped network, listed in ``MANIFEST.json``
(``make int8-weights``; docs/experiments.md, "int8 fine-tuned").
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import torch
from tqdm.auto import tqdm

from .. import dataset, quantize, weights
from ..config import Config, preset
from ..losses import centersnap_loss
from ..models.centersnap import CenterSnap, inference_model
from ..paths import split_dir, weights_dir
from ..utils import atomic_write, cpu_info
from .autoencoder import latent_codes
from .common import cosine_lr, make_adam
from .network import NetSamples, make_loader, to_device

STEPS = 600  # quantization-aware steps at batch 8 (docs/experiments.md, "int8 fine-tuned")
LR = 5e-5  # Adam, cosine to 1 %: near the end of the float run's own schedule
OBSERVE_STEPS = 400  # the activation ranges follow the weights this long, then stay fixed
SEED = 101  # the order and augmentation of the fine-tuning scenes


def finetune(model: CenterSnap, cfg: Config, steps: int = STEPS, lr: float = LR,
             observe_steps: int = OBSERVE_STEPS, out=None, progress: bool = True) -> Path:
    """Quantization-aware fine-tuning of ``model``; writes its int8 weights and returns the file's path.

    The folded network is prepared with ``quantize.prepared_for_training``. ``steps`` Adam steps of the
    training loss (``losses.centersnap_loss``) on the augmented training scenes of ``cfg`` at batch
    ``cfg.net.batch_size`` follow, at learning rate ``lr`` with a cosine decay. The activation ranges are
    observed for the first ``observe_steps`` steps, then fixed. The converted int8 core goes to ``out``
    (default ``<data root>/trained/int8_<preset>_<key>.pt``), written atomically at the end: an interrupted
    run leaves nothing behind and starts over. About 2 s per step on a 2-core AVX2 CPU, 20 minutes for the
    default steps (docs/experiments.md, "int8 fine-tuned").
    """
    if int(steps) < 1 or not 0 <= int(observe_steps) <= int(steps) or not float(lr) > 0:
        raise ValueError(f"finetune needs steps >= 1, 0 <= observe_steps <= steps and lr > 0; got steps={steps}, "
                         f"observe_steps={observe_steps}, lr={lr}")
    if not quantize.int8_available():
        raise ValueError(f"int8 needs PyTorch's x86 int8 kernels ({quantize.ENGINE}), which this build lacks")
    torch.backends.quantized.engine = quantize.ENGINE
    model = model.cpu().eval()
    key = quantize.weights_key(model)
    out = Path(out) if out is not None else weights_dir() / quantize.finetuned_name(cfg, key)
    fast = inference_model(model, "cpu", bf16=False)
    prepared = quantize.prepared_for_training(fast, quantize.example_inputs(fast, cfg))
    t0 = time.perf_counter()
    losses = _train(quantize.Int8CenterSnap(fast, prepared), prepared, cfg, int(steps), float(lr),
                    int(observe_steps), progress)
    prepared.eval()
    payload = {"version": quantize.FINETUNE_VERSION, "weights_key": key,
               "core": quantize.convert_core(prepared).state_dict(),
               "recipe": {"steps": int(steps), "lr": float(lr), "observe_steps": int(observe_steps), "seed": SEED,
                          "batch_size": cfg.net.batch_size, "engine": quantize.ENGINE,
                          "float_modules": list(quantize.FLOAT_MODULES)},
               "losses": losses, "seconds": time.perf_counter() - t0, "torch": str(torch.__version__),
               "provenance": weights.provenance()}
    with atomic_write(out, "wb") as f, warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the packed int8 weights go through the old TypedStorage
        torch.save(payload, f)
    return out


def _train(qat, prepared, cfg: Config, steps: int, lr: float, observe_steps: int, progress: bool) -> list:
    """The optimiser steps of :func:`finetune` on ``qat`` (whose core is ``prepared``); the loss per step."""
    from torch.ao.quantization import disable_observer  # only here: see quantize._prepared on the FX import
    for split in ("train", "val"):
        dataset.ensure_split(cfg, split, progress=progress)
    codes = {**latent_codes(cfg, "train", progress=False), **latent_codes(cfg, "val", progress=False)}  # as training
    samples = NetSamples(split_dir(cfg, "train"), codes, cfg, augment=True, seed=SEED)
    torch.manual_seed(SEED)
    opt = make_adam(prepared.parameters(), lr)
    losses, epoch = [], 0
    bar = tqdm(total=steps, desc="int8 fine-tuning", unit="step", disable=not progress)
    prepared.train()
    while len(losses) < steps:
        samples.set_epoch(epoch)
        epoch += 1
        for batch in make_loader(samples, cfg, True, torch.device("cpu")):
            if len(losses) >= steps:
                break
            if len(losses) == observe_steps:
                prepared.apply(disable_observer)
            batch = to_device(batch, "cpu")
            for group in opt.param_groups:
                group["lr"] = cosine_lr(len(losses), steps, lr, warmup=min(20, steps // 10))
            total, _ = centersnap_loss(qat(batch["rgb"], batch["input_depth"]), batch, cfg)
            opt.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(prepared.parameters(), 10.0)
            opt.step()
            losses.append(float(total.detach()))
            bar.update()
            bar.set_postfix(loss=f"{losses[-1]:.3f}")
    bar.close()
    return losses


def ship(cfg: Config, path, folder=None) -> dict:
    """Copy a fine-tuned int8 file of the shipped network into the shipped folder and list it in the manifest.

    Its ``weights_key`` must be the shipped float network's: an int8 file of other weights is refused.
    The preset's earlier int8 entries are replaced. Returns the new manifest entry.
    """
    path = Path(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        payload = torch.load(path, map_location="cpu", weights_only=True)
    net = weights.find(cfg, "net")
    if net is None or net[1] != "shipped":
        raise ValueError(f"no shipped network of preset {cfg.name!r} to ship int8 weights beside")
    key = quantize.weights_key(weights.load(cfg, "net")[0])
    if payload.get("weights_key") != key or payload.get("version") != quantize.FINETUNE_VERSION:
        raise ValueError(f"{path.name} was fine-tuned from weights {payload.get('weights_key')} (version "
                         f"{payload.get('version')}), not the shipped network's {key} "
                         f"(version {quantize.FINETUNE_VERSION})")
    folder = Path(folder or weights.shipped_weights_dir())
    dst = folder / quantize.finetuned_name(cfg, key)
    if path.resolve() != dst.resolve():
        with atomic_write(dst, "wb") as f:
            f.write(path.read_bytes())
    entry = {"file": dst.name, "kind": quantize.INT8_KIND, "preset": cfg.name, "weights_key": key,
             "for_file": net[0].name, "sha256": weights.sha256_file(dst), "size_bytes": dst.stat().st_size,
             "dtype": f"int8 weights and activations ({quantize.ENGINE}); "
                      f"{', '.join(quantize.FLOAT_MODULES)} in float32",
             "trained_with": {**(payload.get("provenance") or {}), "recipe": payload.get("recipe"),
                              "training_seconds": payload.get("seconds")}}
    manifest = weights.read_manifest(folder)
    kept = [e for e in manifest["files"] if not (e.get("kind") == quantize.INT8_KIND and e.get("preset") == cfg.name)]
    weights.write_manifest({**manifest, "files": [*kept, entry]}, folder)
    return entry


def main(argv=None) -> int:
    """``python -m csnap_lib.train.int8 {finetune,ship}``: make the fine-tuned int8 weights, or ship them."""
    parser = argparse.ArgumentParser(prog="python -m csnap_lib.train.int8", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    f = sub.add_parser("finetune", help="quantization-aware fine-tuning of the preset's network (minutes)")
    f.add_argument("--preset", default="course")
    f.add_argument("--steps", type=int, default=STEPS, help=f"optimiser steps (default {STEPS})")
    f.add_argument("--lr", type=float, default=LR, help=f"learning rate (default {LR})")
    f.add_argument("--observe-steps", type=int, default=OBSERVE_STEPS,
                   help=f"steps that update the activation ranges (default {OBSERVE_STEPS})")
    f.add_argument("--out", type=Path, default=None, help="output file (default: <data root>/trained/int8_...)")
    s = sub.add_parser("ship", help="ship a fine-tuned int8 file beside the shipped network")
    s.add_argument("--preset", default="course")
    s.add_argument("file", type=Path, help="the file `finetune` wrote")
    args = parser.parse_args(argv)
    cfg = preset(args.preset)
    if args.command == "finetune":
        weights.require(cfg, ("ae", "net"))
        info = cpu_info()
        print(f"fine-tuning the int8 network of preset {cfg.name!r} on {info.get('model')} "
              f"(amx_bf16: {info.get('amx_bf16')}, {torch.get_num_threads()} threads)", flush=True)
        path = finetune(weights.load(cfg, "net")[0], cfg, args.steps, args.lr, args.observe_steps, args.out)
        print(f"wrote {path}; `Predictor(precision=\"int8\")` loads it for these float weights")
    else:
        entry = ship(cfg, args.file)
        print(f"shipped {entry['file']} ({entry['size_bytes'] / 1e6:.1f} MB, sha256 {entry['sha256'][:12]}...)")
    return 0


if __name__ == "__main__":
    import sys

    from ..cli import run_cli
    sys.exit(run_cli(main, prog="python -m csnap_lib.train.int8"))

"""Benchmarks that print their figures: ``python -m csnap_lib.bench [--only NAME ...] [--json PATH]``.

Timings are measured here, never asserted in unit tests. Each benchmark is a function returning a
dictionary of named figures; ``BENCHES`` maps a name (for ``--only``) to it. The figures of all selected
benchmarks are printed and, with ``--json``, written to one JSON file.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path


def timeit(fn, repeat: int = 10, warmup: int = 2) -> float:
    """Median wall time of ``fn()`` in seconds over ``repeat`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


# ---- benchmark functions (each returns {figure_name: value}) -------------------------------------
def bench_render(n: int = 200, workers: int = 2) -> dict:
    """Scene generation at the course resolution: composition + rendering + writing, all workers.

    ``render_scenes_per_s`` counts the whole run of ``python -m csnap_lib.dataset generate`` (pool start-up
    included) over ``n`` scenes; ``render_ms_per_scene_1worker`` is the single-process cost of one scene.
    """
    import tempfile

    from csnap_lib import dataset, render
    from csnap_lib.config import preset

    cfg = preset("course")
    with tempfile.TemporaryDirectory() as tmp:
        dataset.generate("course", "train", 4, 0, f"{tmp}/warm", workers=1, progress=False)  # shape caches
        t0 = time.perf_counter()
        dataset.generate("course", "train", n, 0, f"{tmp}/all", workers=workers, progress=False)
        total = time.perf_counter() - t0
        r = render.get_renderer(cfg.render.width, cfg.render.height)
        single = timeit(lambda: dataset.save_scene(f"{tmp}/one.npz", dataset.make_scene(cfg, "train", 7, 0, r)),
                        repeat=10, warmup=1)
    return {"render_scenes_per_s": round(n / total, 1), "render_workers": workers,
            "render_ms_per_scene_1worker": round(single * 1000, 1)}


def bench_network(repeat: int = 30) -> dict:
    """The CenterSnap forward pass (batch 1, eval) and the reconstruction of 6 objects from its maps.

    ``network_ms_WxH``: median forward time of the inference set-up of notebook 05 (BatchNorm folded,
    ``channels_last``, bf16 autocast where the CPU has native bf16, fp32 otherwise; CUDA when present);
    ``network_ms_WxH_unfolded`` the same model with its BatchNorm layers kept; ``..._min`` the fastest call (on
    a CPU shared with other work the median includes waits for the second core). ``reconstruction_ms``: peak
    extraction on a 640x480 output, reading 6 vectors, SVD+, decoding 6 shape codes with the course's decoder
    (``cfg.ae.n_out_points`` points; ``reconstruction_ms_2048`` with the paper's 2048) and moving the points
    into the camera frame.
    """
    import numpy as np
    import torch

    from csnap_lib import inference
    from csnap_lib.config import preset
    from csnap_lib.models import centersnap
    from csnap_lib.models.autoencoder import PointCloudAE

    torch.manual_seed(0)
    device = centersnap.default_device()
    model = centersnap.build_model(preset("course"), device).eval()
    fast = centersnap.fold_batchnorm(model)
    figures = {"network_params": centersnap.count_parameters(model), "network_device": device.type,
               "network_autocast": str(centersnap.autocast_dtype(device)).replace("torch.", "")}
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for w, h in ((320, 240), (640, 480)):
        rgb = torch.rand(1, 3, h, w, device=device)
        depth = 0.5 + torch.rand(1, 1, h, w, device=device)
        for name, m in ((f"network_ms_{w}x{h}", fast), (f"network_ms_{w}x{h}_unfolded", model)):
            times = []

            def step(m=m, rgb=rgb, depth=depth, times=times):
                t0 = time.perf_counter()
                m(rgb, depth)
                sync()
                times.append(time.perf_counter() - t0)
            with torch.no_grad(), centersnap.autocast_context(device):
                figures[name] = round(1e3 * timeit(step, repeat=repeat, warmup=3), 2)
            figures[name + "_min"] = round(1e3 * min(times[3:]), 2)  # the undisturbed cost on a shared CPU
        figures[f"network_gflops_{w}x{h}"] = round(centersnap.count_flops(model, h, w) / 1e9, 2)

    rng = np.random.default_rng(0)
    heat = np.zeros((60, 80), np.float32)  # a 640x480 output with 6 objects
    cells = [(8, 10), (15, 40), (30, 70), (45, 20), (50, 55), (25, 25)]
    for r, c in cells:
        heat[r - 1:r + 2, c - 1:c + 2] = 0.5
        heat[r, c] = 0.9
    params = rng.normal(size=(141, 60, 80)).astype(np.float32)
    for label, n_points in (("reconstruction_ms", preset("course").ae.n_out_points), ("reconstruction_ms_2048", 2048)):
        ae = PointCloudAE(128, n_points).eval()

        def reconstruct(ae=ae):
            peaks = inference.extract_peaks(heat, 0.3)
            code, R, t, s = inference.split_params(torch.from_numpy(inference.read_vectors(params, peaks)))
            pts = ae.decode(code)  # (6, n_points, 3) canonical
            return (s[:, None, None] * pts) @ R.transpose(1, 2) + t[:, None, :]  # (6, n_points, 3) camera

        times = []

        def timed(reconstruct=reconstruct, times=times):
            t0 = time.perf_counter()
            reconstruct()
            times.append(time.perf_counter() - t0)
        with torch.no_grad():
            assert reconstruct().shape == (6, n_points, 3)
            figures[label] = round(1e3 * timeit(timed, repeat=repeat, warmup=3), 2)
        figures[label + "_min"] = round(1e3 * min(times[3:]), 2)
    return figures


def bench_ae(repeat: int = 10) -> dict:
    """One training step of the course's shape auto-encoder (notebook 04) and its parts.

    ``ae_train_step_s``: median time of forward, Chamfer loss, backward and Adam update at batch 32 with
    1024 input points and the course decoder (``cfg.ae.n_out_points``) against 2048-point targets;
    ``ae_chamfer_s`` the Chamfer distance alone (forward + backward) and ``ae_chamfer_dense_s`` the same
    with autograd through the full distance matrix (``cdist`` + ``min``), for comparison;
    ``ae_encode_ms_per_shape`` the eval-mode encoder. ``ae_train_step_s_preset`` is the step at the course
    preset's own batch size and ``ae_course_train_min_estimate`` that times the preset's steps (the training
    time of ``make weights``, without data loading). ``tcmalloc`` says whether it was preloaded.
    """
    import os

    import torch

    from csnap_lib.config import preset
    from csnap_lib.losses import chamfer_distance
    from csnap_lib.models.autoencoder import build_autoencoder

    cfg = preset("course").ae
    g = torch.Generator().manual_seed(0)
    target = torch.rand(32, 2048, 3, generator=g) - 0.5  # (32, 2048, 3)
    inp = target[:, :1024].clone()  # (32, 1024, 3)
    torch.manual_seed(0)
    model = build_autoencoder(cfg)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)

    def step(b=32):
        loss = chamfer_distance(model(inp[:b]), target[:b])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    pred = (target[:, : cfg.n_out_points] + 0.01).requires_grad_()

    def chamfer():
        chamfer_distance(pred, target).backward()

    def chamfer_dense():
        d = torch.cdist(pred, target) ** 2  # (32, n_out, 2048), in the autograd graph
        (d.min(dim=2).values.mean(1) + d.min(dim=1).values.mean(1)).mean().backward()

    figures = {"ae_train_step_s": round(timeit(step, repeat=repeat, warmup=2), 3),
               "ae_chamfer_s": round(timeit(chamfer, repeat=repeat, warmup=2), 3),
               "ae_chamfer_dense_s": round(timeit(chamfer_dense, repeat=max(3, repeat // 2), warmup=1), 3)}
    preset_step = timeit(lambda: step(cfg.batch_size), repeat=repeat, warmup=2)
    figures["ae_train_step_s_preset"] = round(preset_step, 3)
    figures["ae_course_train_min_estimate"] = round(preset_step * cfg.steps / 60, 1)
    model.eval()
    with torch.no_grad():
        figures["ae_encode_ms_per_shape"] = round(1e3 * timeit(lambda: model.encode(inp), repeat=repeat) / 32, 2)
    figures["ae_params"] = sum(p.numel() for p in model.parameters())
    figures["tcmalloc"] = "tcmalloc" in os.environ.get("LD_PRELOAD", "")
    return figures


def bench_train(repeat: int = 10) -> dict:
    """One joint-training step of the CenterSnap network at the course preset (notebook 07).

    ``train_step_s``: median time of ``train.network_train_step`` (autocast forward, combined loss, backward,
    clipping, Adam) on a batch of ``cfg.net.batch_size`` course-resolution scenes already in memory: the
    compute of a step. ``train_data_s_per_batch`` is preparing such a batch in the training process (targets
    from the raw ground truth, depth noise, colour jitter, collation) from scenes cached in memory, as the
    course preset does (``num_workers=0``); ``train_step_total_s`` their sum, and
    ``train_epoch_min_estimate`` one epoch of the course training split at that rate. The scenes are the
    first of the course train split when it exists, else the committed sample scenes; the shape codes are
    the cached ones when present, else random (the timing does not depend on their values).
    """
    import tempfile

    import numpy as np
    import torch

    from csnap_lib import dataset, paths, train
    from csnap_lib.config import preset
    from csnap_lib.models.centersnap import build_model, default_device

    cfg = preset("course")
    b = cfg.net.batch_size
    device = default_device()
    train_dir = paths.split_dir("course", "train")
    codes_path = train.latent_codes_path(cfg, "train")
    codes = {}
    if codes_path.exists():
        with np.load(codes_path) as z:
            codes = {int(i): c for i, c in zip(z["shape_ids"], z["codes"])}
    with tempfile.TemporaryDirectory() as tmp:
        files = sorted(train_dir.glob("scene_*.npz"))[:b] if train_dir.is_dir() else []
        source = "course train split"
        if len(files) < b:
            sample = sorted(paths.sample_dir().glob("course_*.npz"))
            files = [sample[k % len(sample)] for k in range(b)]
            source = "committed sample scenes"
        rng = np.random.default_rng(0)
        for k, f in enumerate(files):
            Path(tmp, f"scene_{k:05d}.npz").symlink_to(Path(f).resolve())
            for sid in dataset.load_scene(f)["shape_ids"]:  # a random code for any instance the cache lacks
                codes.setdefault(int(sid), rng.normal(size=cfg.ae.latent_dim).astype(np.float32))
        samples = train.NetSamples(tmp, codes, cfg, augment=True, seed=0)
        items = [samples[k] for k in range(b)]  # fills the in-memory cache
        data_s = timeit(lambda: train.collate_net([samples[k] for k in range(b)]), repeat=repeat, warmup=1)
    batch = train._to_device(train.collate_net(items), device)
    torch.manual_seed(0)
    model = build_model(cfg, device).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.net.lr)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    def step():
        train.network_train_step(model, opt, batch, cfg, device, cfg.net.lr)
        sync()
    step_s = timeit(step, repeat=repeat, warmup=3)
    n_train = cfg.data.n_train
    return {"train_step_s": round(step_s, 3), "train_data_s_per_batch": round(data_s, 3),
            "train_step_total_s": round(step_s + data_s, 3), "train_batch": b,
            "train_resolution": f"{cfg.render.width}x{cfg.render.height}", "train_device": str(device),
            "train_epoch_min_estimate": round((n_train // b) * (step_s + data_s) / 60, 1),
            "train_scenes": source}


# (insert new benchmark functions above this line)

BENCHES: dict = {
    "render": bench_render,
    "network": bench_network,
    "ae": bench_ae,
    "train": bench_train,
    # (insert new registry entries above this line)
}


def main(argv=None) -> dict:
    """Run the selected benchmarks, print each figure and optionally write them as JSON."""
    parser = argparse.ArgumentParser(prog="python -m csnap_lib.bench", description=__doc__)
    parser.add_argument("--only", nargs="+", choices=sorted(BENCHES), help="benchmarks to run (default: all)")
    parser.add_argument("--json", type=Path, help="write the figures to this JSON file")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    figures: dict = {"torch_threads": args.threads}
    for name in args.only or sorted(BENCHES):
        print(f"== {name}", flush=True)
        result = BENCHES[name]()
        for key, value in result.items():
            print(f"{key:>28s}: {value}", flush=True)
        figures.update(result)
    if args.json:
        from csnap_lib.utils import atomic_write

        with atomic_write(args.json, "w") as f:
            json.dump(figures, f, indent=2)
        print(f"wrote {args.json}")
    return figures


if __name__ == "__main__":
    main()

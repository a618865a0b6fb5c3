"""What this machine offers the course: versions, threads, the CPU's bf16 path, headless rendering (notebook 00)."""

from __future__ import annotations

import os
import platform

import numpy as np
import torch

from . import render
from .utils import cpu_has_bf16


def environment_report() -> dict:
    """Versions, threads and capabilities of this machine, as a dictionary (notebook 00).

    ``headless_rendering`` holds ``render.check_headless()`` or the reason it failed, so a broken renderer
    shows in the report instead of stopping it.
    """
    report = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "cuda_available": torch.cuda.is_available(),
        "bf16_fast_path": cpu_has_bf16(),
        "tcmalloc_preloaded": "tcmalloc" in os.environ.get("LD_PRELOAD", ""),
    }
    try:
        report["headless_rendering"] = render.check_headless()
    except Exception as exc:  # report any failure of the renderer, do not crash the report
        report["headless_rendering"] = f"failed: {type(exc).__name__}: {exc}"
    return report

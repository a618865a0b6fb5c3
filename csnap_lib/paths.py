"""Where the course keeps its data and cached weights (notebook ``00``).

Everything lives under one data root: ``data_small/`` at the top of the repository by default, or the
folder named by the ``CSNAP_DATA`` environment variable. Notebooks ask this module for paths and never use
relative ``../`` paths (``pytest --nbmake`` runs each notebook with its own folder as working directory).
"""

from __future__ import annotations

import os
from pathlib import Path

import platformdirs

from .config import check_split

REPO_ROOT = Path(__file__).resolve().parent.parent


def in_checkout() -> bool:
    """True when the package runs from a source checkout (``pyproject.toml`` and ``data_small/`` beside it)."""
    return (REPO_ROOT / "pyproject.toml").is_file() and (REPO_ROOT / "data_small").is_dir()


def data_root() -> Path:
    """The data root: ``$CSNAP_DATA`` if set, else ``<repo>/data_small`` in a checkout, else a per-user data folder."""
    env = os.environ.get("CSNAP_DATA")
    if env:
        return Path(env).expanduser().resolve()
    if in_checkout():
        return REPO_ROOT / "data_small"
    return platformdirs.user_data_path("csnap", appauthor=False)


def sample_dir() -> Path:
    """The small committed sample of course scenes (``data_small/sample``; always inside the repo)."""
    return REPO_ROOT / "data_small" / "sample"


def split_dir(preset, split: str) -> Path:
    """Folder of a generated split, e.g. ``data_small/course/train`` (``split`` checked by ``config.check_split``).

    ``preset`` is a preset's name or a ``Config``, whose ``data_folder`` keeps scenes drawn from another
    camera band apart from the preset's."""
    folder = preset if isinstance(preset, str) else preset.data_folder
    return data_root() / folder / check_split(split)


def weights_dir() -> Path:
    """Folder of the weights you train (``<data root>/trained``, git-ignored; see ``csnap_lib.weights``)."""
    return data_root() / "trained"


def shipped_weights_dir() -> Path:
    """Folder of the course's shipped weights and their ``MANIFEST.json`` (``data_small/weights``, committed)."""
    return REPO_ROOT / "data_small" / "weights"


def cache_dir() -> Path:
    """Folder for other cached artefacts (shape banks, evaluation results)."""
    return data_root() / "cache"


def ensure_dir(path: Path) -> Path:
    """Create ``path`` (and parents) if needed and return it."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    return path

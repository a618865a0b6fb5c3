"""Named configuration presets for the whole course (introduced in ``00_welcome``).

Nobody hand-edits twenty numbers in a notebook cell: a notebook picks a preset by name::

    from csnap_lib.config import preset
    cfg = preset("course")          # or preset() to honour CSNAP_FAST

Three presets exist:

* ``tiny``   -- CI and smoke runs (160x120, a few dozen scenes, seconds of training).
* ``course`` -- teaching on a 2-core laptop CPU (320x240, a few thousand scenes, minutes).
* ``paper``  -- the paper's 640x480 resolution, meant for a GPU.

``CSNAP_FAST=1`` (set by ``make test``) makes :func:`preset` with no argument return ``tiny``.

Every split is ``"train"``, ``"val"`` or ``"test"`` (:data:`SPLITS`, :func:`check_split`). A config knows each
split's number of scenes, their generator seed and the shape instances per category
(:meth:`Config.scene_count`, :meth:`Config.scene_seed`, :meth:`Config.instances_per_category`).
This module imports nothing from ``csnap_lib``, so every other module may import it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field

PRESET_NAMES = ("tiny", "course", "paper")
SPLITS = ("train", "val", "test")
MIN_PIXELS_REFERENCE_SIZE = (240, 320)
"""``(height, width)`` at which the course states its pixel-count thresholds (the course resolution).

``NetConfig.min_visible_pixels`` and the mug-handle threshold of ``dataset.render_spec`` are given at this size.
At another image size they scale with the image area (``targets.min_pixels_at``).
"""


FINGERPRINT_NEUTRAL = {"net": {"inputs": "rgbd", "finetune_steps": 0, "finetune_lr": 5e-5},
                       "data": {"camera_distance_m": [0.55, 1.3], "camera_elevation_deg": [25.0, 65.0],
                                "focal_scale": 1.0, "layout_scale": 1.0}}
"""Fields added after weights were shipped, with the value that means "as before".

:meth:`Config.fingerprint` leaves a field out while it holds this value, so adding it kept every key.
"""


def check_split(split: str) -> str:
    """Return ``split`` if it is one of :data:`SPLITS`, else raise a ``ValueError`` naming the three.

    The one check of every module that takes a split name (the splits appear in notebooks 02 and 03).
    """
    if not isinstance(split, str) or split not in SPLITS:
        raise ValueError(f"split must be 'train', 'val' or 'test', got {split!r}")
    return split


@dataclass(frozen=True)
class RenderConfig:
    """Image size of the rendered RGB-D frames (width x height, pixels)."""

    width: int = 320
    height: int = 240


@dataclass(frozen=True)
class ShapeConfig:
    """How many procedural instances per category each split of the shape bank holds."""

    n_train: int = 200  # instances per category used for training (auto-encoder and scenes)
    n_val: int = 20
    n_test: int = 20  # novel instances, only seen in test scenes
    n_points: int = 2048  # canonical surface sample per instance (auto-encoder ground truth)

    def __post_init__(self):
        # shapes.split_seeds gives each split at most 1000 instance seeds (the split's seed range)
        for split in SPLITS:
            n = getattr(self, f"n_{split}")
            if not 0 <= n <= 1000:
                raise ValueError(f"ShapeConfig.n_{split} must be an integer in [0, 1000] (instances per category; "
                                 f"shapes.split_seeds has 1000 seeds per split), got {n!r}")


@dataclass(frozen=True)
class DataConfig:
    """Scene counts per split and what a scene contains."""

    n_train: int = 3000
    n_val: int = 200
    n_test: int = 300
    min_objects: int = 2
    max_objects: int = 6
    p_distractor: float = 0.5  # probability that a scene also holds one distractor (class 0)
    seed_train: int = 0
    seed_val: int = 1
    seed_test: int = 2
    # the band the generator draws its cameras from (scenes.sample_camera; the camera sweep of notebook 09)
    camera_distance_m: tuple = (0.55, 1.3)  # from the point the camera looks at
    camera_elevation_deg: tuple = (25.0, 65.0)  # above the table plane
    # the camera's focal length over the course camera's (geometry.intrinsics); 2 gives an object the pixels
    # it has in the paper's 640x480 images, over a quarter of the view
    focal_scale: float = 1.0
    layout_scale: float = 1.0  # the radius of the area the objects stand in, over the default (scenes.sample_scene)

    def __post_init__(self):
        # scenes.sample_scene draws between min_objects and max_objects objects, at least one
        if not 1 <= self.min_objects <= self.max_objects:
            raise ValueError(f"DataConfig needs 1 <= min_objects <= max_objects (scenes.sample_scene), got "
                             f"min_objects={self.min_objects!r}, max_objects={self.max_objects!r}")
        for name in ("camera_distance_m", "camera_elevation_deg"):  # (1, 2), [1, 2] and (1.0, 2.0) are one band
            band = getattr(self, name)
            if not (isinstance(band, (tuple, list)) and len(band) == 2):
                raise ValueError(f"DataConfig.{name} must be a (low, high) pair, got {band!r}")
            object.__setattr__(self, name, (float(band[0]), float(band[1])))
        (d0, d1), (e0, e1) = self.camera_distance_m, self.camera_elevation_deg
        if not (0 < d0 <= d1 and 0 < e0 <= e1 < 90):
            raise ValueError("DataConfig needs 0 < low <= high for camera_distance_m (m) and 0 < low <= high < 90 "
                             f"for camera_elevation_deg (degrees), got {self.camera_distance_m!r} and "
                             f"{self.camera_elevation_deg!r}")
        for name in ("focal_scale", "layout_scale"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.25 <= value <= 4:
                raise ValueError(f"DataConfig.{name} must be a number in [0.25, 4], got {value!r}")
            object.__setattr__(self, name, float(value))

    @property
    def default_cameras(self) -> bool:
        """Whether the cameras and the layout are the generator's default (the band ``scenes.CAMERA_DISTANCE_M``
        and ``CAMERA_ELEVATION_DEG``, ``focal_scale`` and ``layout_scale`` 1), as every shipped network saw."""
        neutral = FINGERPRINT_NEUTRAL["data"]  # lists, as a stored configuration holds them
        return (list(self.camera_distance_m) == neutral["camera_distance_m"]
                and list(self.camera_elevation_deg) == neutral["camera_elevation_deg"]
                and self.focal_scale == neutral["focal_scale"] and self.layout_scale == neutral["layout_scale"])


@dataclass(frozen=True)
class AEConfig:
    """The PointNet shape auto-encoder (notebook 04)."""

    latent_dim: int = 128
    n_in_points: int = 1024  # random subset of the 2048-point ground truth fed to the encoder
    n_out_points: int = 1024  # decoder output (the official code outputs 2048)
    batch_size: int = 16
    lr: float = 1e-3  # Adam; warm-up over steps/50, then cosine to 1 % (train.cosine_lr)
    steps: int = 1200
    jitter: float = 0.01  # std of the per-point jitter augmentation (unit-diagonal units)
    seed: int = 0


@dataclass(frozen=True)
class NetConfig:
    """The CenterSnap network and its training (notebooks 05-07)."""

    stem_channels: int = 32  # C_s of each RGB / depth stem (paper III-C)
    fpn_channels: int = 64
    head_channels: int = 64
    output_stride: int = 8  # R in the paper
    batch_size: int = 8
    lr: float = 2e-3  # Adam (see docs/experiments.md, "Loss weights and learning rate")
    warmup_steps: int = 200
    epochs: int = 8
    patience: int = 4  # early stopping on the validation loss
    p_clean_depth: float = 0.5  # share of training samples whose input depth is left clean (the rest get
    # depth_noise): the test scenes' depth is clean, and a network trained on noisy depth only misreads it
    # (notebook 07; see docs/experiments.md, "Clean input depth for half the samples")
    num_workers: int = 0  # data in the training process: on 2 cores, loader workers slow torch down (OpenMP)
    heatmap_sigma_scale: float = 0.25  # sigma (px) = this x projected object diameter (px)
    mask_threshold: float = 0.3  # loss mask: ground-truth heatmap above this value
    balance_objects: bool = True  # the 141-D loss weighs every object the same (cells weighted 1/count), not
    # every cell: a laptop owns ~180 cells of the course grid, a mug ~20 (targets.build_targets, "weight")
    facing_bins: int = 24  # which way a camera, laptop or mug faces (geometry.facing_angle_deg), classified into
    # this many 15-degree bins by extra channels of the parameter head (0: none): a regression of the 3x3 rotation
    # hedges between the ways a small object could face and lands between them (notebook 08); a classification
    # keeps the modes apart
    lambda_facing: float = 5.0  # weight of the facing-angle cross-entropy (soft labels, see facing.facing_loss)
    facing_label_sigma_bins: float = 1.0  # spread of the soft labels around the true angle, in bins
    peak_threshold: float = 0.3  # inference: heatmap peaks above this value
    lambda_heat: float = 100.0  # paper weights (Sec. III-D)
    lambda_o3d: float = 1.0
    lambda_depth: float = 1.0
    lambda_sem: float = 10.0  # the course's semantic head (not in the paper): its cross-entropy, mostly over
    # background cells, is small; at weight 1 it is the smallest term by far (see docs/experiments.md,
    # "Loss weights and learning rate")
    heatmap_mode: str = "scale"  # "scale" (paper: sigma from object size) or "mask_cov" (official code)
    heatmap_min_sigma_px: float = 6.0  # floor on the scale-based sigma, so every peak survives the grid
    min_visible_pixels: int = 30  # fewer visible pixels -> no peak (given at 320x240, scaled with area)
    max_peaks: int = 20  # inference: at most this many detections per image
    latent_unit: float = 0.0  # loss units of the 141 channels (errors are measured in these, Huber delta 1);
    # latent 0 = automatic: a tenth of the spread of the auto-encoder's codes (targets.latent_unit)
    rotation_unit: float = 0.033  # an entry error of 0.033 is a turn of about 2 degrees
    translation_unit_m: float = 0.01
    scale_unit_m: float = 0.01
    depth_unit_m: float = 0.01  # loss unit of the auxiliary depth
    seed: int = 0
    inputs: str = "rgbd"  # what the backbone reads: "rgbd" (the paper's network), "rgb" or "depth" (the input
    # rows of the paper's Table III ablation; csnap_lib.ablation, notebook 07)
    finetune_steps: int = 600  # after the epochs: optimiser steps with every BatchNorm folded into its
    # convolution (train.network.finetune_folded, notebook 07): the network then trains as it will run
    # (docs/experiments.md#folded-finetune); 0: none
    finetune_lr: float = 5e-5  # peak learning rate of those steps (cosine schedule)

    def __post_init__(self):
        # models.centersnap.CenterSnap builds its heads at stride 8 and refuses another output_stride
        if self.output_stride != 8:
            raise ValueError(f"NetConfig.output_stride must be 8: the CenterSnap network's heads are built at "
                             f"stride 8 (models.centersnap.CenterSnap refuses other values), "
                             f"got {self.output_stride!r}")
        if self.inputs not in ("rgbd", "rgb", "depth"):  # models.backbone.INPUTS
            raise ValueError(f"NetConfig.inputs must be 'rgbd', 'rgb' or 'depth' (the images the backbone reads), "
                             f"got {self.inputs!r}")
        if not isinstance(self.finetune_steps, int) or self.finetune_steps < 0 or not self.finetune_lr > 0:
            raise ValueError(f"NetConfig.finetune_steps must be an integer >= 0 and finetune_lr > 0 (the folded "
                             f"fine-tuning of train.network), got {self.finetune_steps!r} and {self.finetune_lr!r}")
        # targets.heatmap_targets knows these two heatmap rules only
        if self.heatmap_mode not in ("scale", "mask_cov"):
            raise ValueError(f"NetConfig.heatmap_mode must be 'scale' or 'mask_cov' (the two rules of "
                             f"targets.heatmap_targets), got {self.heatmap_mode!r}")


@dataclass(frozen=True)
class Config:
    """One preset: every number the course needs, grouped by topic."""

    name: str
    render: RenderConfig = field(default_factory=RenderConfig)
    shapes: ShapeConfig = field(default_factory=ShapeConfig)
    data: DataConfig = field(default_factory=DataConfig)
    ae: AEConfig = field(default_factory=AEConfig)
    net: NetConfig = field(default_factory=NetConfig)

    @property
    def image_size(self) -> tuple[int, int]:
        """``(height, width)`` of the rendered images."""
        return (self.render.height, self.render.width)

    def scene_count(self, split: str) -> int:
        """The number of scenes of ``split`` (``data.n_train``, ``n_val`` or ``n_test``; notebook 03).

        The default size of a generated split (``dataset.ensure_split``, the generator CLI).
        """
        return getattr(self.data, f"n_{check_split(split)}")

    def scene_seed(self, split: str) -> int:
        """The generator seed of ``split``'s scenes (``data.seed_train``, ``seed_val`` or ``seed_test``; notebook 03).

        Scene ``i`` of the split is drawn from ``(seed, i)`` alone, so the seed names the split's scenes.
        """
        return getattr(self.data, f"seed_{check_split(split)}")

    def instances_per_category(self, split: str) -> int:
        """Shape instances per category in ``split`` (``shapes.n_train``, ``n_val`` or ``n_test``; notebook 02).

        The size of the split's shape bank and the pool its scenes draw from (``dataset.instance_seeds``).
        """
        return getattr(self.shapes, f"n_{check_split(split)}")

    @property
    def data_folder(self) -> str:
        """The folder name of this configuration's scenes under the data root: the preset's name, with the
        data section's fingerprint appended when the cameras are not the generator's default band (notebook 09:
        scenes from other cameras must not mix with the preset's)."""
        return self.name if self.data.default_cameras else f"{self.name}_cameras_{self.fingerprint('data')}"

    def to_dict(self) -> dict:
        """A JSON-serialisable dictionary of every field."""
        return dataclasses.asdict(self)

    def fingerprint(self, *sections: str) -> str:
        """A short hash of the named sections (all when none given), used to key cached weights."""
        d = json.loads(json.dumps(self.to_dict()))  # tuples become lists, as in a stored configuration
        for section, fields in FINGERPRINT_NEUTRAL.items():
            for name, neutral in fields.items():
                if d[section][name] == neutral:
                    del d[section][name]
        picked = {k: d[k] for k in (sections or d.keys())}
        blob = json.dumps(picked, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:10]

    def replace(self, **sections) -> "Config":
        """A copy with whole sections or single fields replaced.

        ``cfg.replace(ae={"steps": 10})`` changes one field of one section.
        """
        new = {}
        for key, value in sections.items():
            if key not in {f.name for f in dataclasses.fields(self)}:
                raise ValueError(f"Config has no section {key!r}; expected one of "
                                 f"{[f.name for f in dataclasses.fields(self)]}")
            current = getattr(self, key)
            if isinstance(value, dict):
                value = dataclasses.replace(current, **value)
            new[key] = value
        return dataclasses.replace(self, **new)


def _tiny() -> Config:
    return Config(
        name="tiny",
        render=RenderConfig(width=160, height=120),
        shapes=ShapeConfig(n_train=8, n_val=2, n_test=3),
        data=DataConfig(n_train=48, n_val=8, n_test=8),
        ae=AEConfig(steps=50, batch_size=16, n_in_points=256, n_out_points=512),
        net=NetConfig(batch_size=4, epochs=2, warmup_steps=5, num_workers=0, patience=2, finetune_steps=0),
    )


def _course() -> Config:
    return Config(name="course")


def _paper() -> Config:
    return Config(
        name="paper",
        render=RenderConfig(width=640, height=480),
        shapes=ShapeConfig(n_train=400, n_val=40, n_test=40),
        data=DataConfig(n_train=20000, n_val=500, n_test=1000),
        ae=AEConfig(steps=5000, batch_size=64, n_out_points=2048),
        net=NetConfig(batch_size=16, epochs=40, warmup_steps=500, patience=6, num_workers=6),
    )


_PRESETS = {"tiny": _tiny, "course": _course, "paper": _paper}


def net_config(cfg) -> NetConfig:
    """The network settings of ``cfg``: a ``Config`` (its ``.net``), a ``NetConfig`` itself, or ``None`` (defaults)."""
    if cfg is None:
        return NetConfig()
    if isinstance(cfg, Config):
        return cfg.net
    if isinstance(cfg, NetConfig):
        return cfg
    raise ValueError(f"cfg: expected a Config, a NetConfig or None, got {type(cfg).__name__}")


def fast_mode() -> bool:
    """True when ``CSNAP_FAST=1`` is set (the test command sets it)."""
    return os.environ.get("CSNAP_FAST", "0").strip() in ("1", "true", "True", "yes")


def preset(name: str | None = None) -> Config:
    """Return a named preset (see the module docstring); ``None`` means ``tiny`` in fast mode else ``course``.

    Introduced in ``00_welcome``.
    """
    if name is None:
        name = "tiny" if fast_mode() else "course"
    if name not in _PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {PRESET_NAMES}")
    return _PRESETS[name]()

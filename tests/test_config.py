"""``csnap_lib.config``: split names, per-split numbers, and the values a config refuses."""

import pickle

import pytest

from csnap_lib import config, paths
from csnap_lib.config import PRESET_NAMES, SPLITS, preset


def test_split_names_are_checked_in_one_place():
    assert SPLITS == ("train", "val", "test")
    assert [config.check_split(s) for s in SPLITS] == list(SPLITS)
    for bad in ("dev", "Train", "", None, 0):
        with pytest.raises(ValueError, match="split must be 'train', 'val' or 'test', got"):
            config.check_split(bad)
    with pytest.raises(ValueError, match="got 'dev'"):
        paths.split_dir("tiny", "dev")


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_the_per_split_numbers_are_the_section_fields(name):
    cfg = preset(name)
    for split in SPLITS:
        assert cfg.scene_count(split) == getattr(cfg.data, f"n_{split}")
        assert cfg.scene_seed(split) == getattr(cfg.data, f"seed_{split}")
        assert cfg.instances_per_category(split) == getattr(cfg.shapes, f"n_{split}")
    for method in (cfg.scene_count, cfg.scene_seed, cfg.instances_per_category):
        with pytest.raises(ValueError, match="split must be"):
            method("dev")


def test_a_replaced_copy_answers_with_its_own_numbers_and_pickles():
    cfg = preset("tiny").replace(data={"n_val": 5, "seed_val": 7}, shapes={"n_test": 4})
    assert (cfg.scene_count("val"), cfg.scene_seed("val"), cfg.instances_per_category("test")) == (5, 7, 4)
    assert pickle.loads(pickle.dumps(cfg)) == cfg  # generator worker processes receive the config pickled


def test_the_pixel_reference_size_is_the_course_resolution():
    assert config.MIN_PIXELS_REFERENCE_SIZE == preset("course").image_size == (240, 320)


@pytest.mark.parametrize("section, change, match", [
    ("net", {"output_stride": 4}, "output_stride must be 8.*heads are built at stride 8"),
    ("net", {"heatmap_mode": "gauss"}, "heatmap_mode must be 'scale' or 'mask_cov'"),
    ("data", {"min_objects": 0}, "1 <= min_objects <= max_objects"),
    ("data", {"min_objects": 4, "max_objects": 3}, "1 <= min_objects <= max_objects"),
    ("shapes", {"n_train": 1001}, r"n_train must be an integer in \[0, 1000\]"),
    ("shapes", {"n_val": -1}, r"n_val must be an integer in \[0, 1000\]"),
])
def test_values_the_code_cannot_honour_are_refused_when_the_config_is_made(section, change, match):
    with pytest.raises(ValueError, match=match):
        preset("tiny").replace(**{section: change})

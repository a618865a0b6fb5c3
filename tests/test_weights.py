"""Shipped and trained weights: the loading order, the sha256 check, half-precision files, checkpoint identity."""

import json
import os
import time

import pytest
import torch

from csnap_lib import paths, quantize, weights
from csnap_lib.config import preset
from csnap_lib.models.autoencoder import build_autoencoder
from csnap_lib.models.centersnap import CenterSnap

TINY = preset("tiny")


@pytest.fixture
def trained_tiny(tmp_data_root, tmp_path, monkeypatch):
    """Untrained tiny models saved as 'trained' weights, and an empty shipped folder of their own."""
    torch.manual_seed(0)
    ae, net = build_autoencoder(TINY.ae), CenterSnap(TINY)
    weights.save_autoencoder(weights.trained_path(TINY, "ae"), ae, TINY)
    weights.save_network(weights.trained_path(TINY, "net"), net, TINY, {"epoch": [1], "time_s": [12.5]})
    shipped = tmp_path / "shipped"
    monkeypatch.setattr(weights, "shipped_weights_dir", lambda: shipped)
    monkeypatch.delenv(weights.CHOICE_ENV, raising=False)
    return ae, net, shipped


def test_trained_weights_live_under_the_data_root(tmp_data_root):
    assert weights.trained_path(TINY, "net").parent == tmp_data_root / "trained"
    assert weights.trained_path(TINY, "ae").name == f"autoencoder_tiny_{TINY.fingerprint('ae', 'shapes')}.pt"
    assert paths.shipped_weights_dir() == paths.REPO_ROOT / "data_small" / "weights"


def test_find_prefers_shipped_and_trained_on_request(trained_tiny, monkeypatch):
    _, _, shipped = trained_tiny
    assert weights.find(TINY, "net")[1] == "trained"  # nothing shipped yet
    manifest = weights.ship(TINY, folder=shipped, figures={"direct": {"iou50": 1.0}})
    assert {e["kind"] for e in manifest["files"]} == {"ae", "net"}
    assert manifest["test_figures"]["tiny"]["direct"]["iou50"] == 1.0
    path, origin = weights.find(TINY, "net")
    assert origin == "shipped" and path.parent == shipped
    monkeypatch.setenv(weights.CHOICE_ENV, "trained")
    assert weights.find(TINY, "net") == (weights.trained_path(TINY, "net"), "trained")
    monkeypatch.setenv(weights.CHOICE_ENV, "mine")
    with pytest.raises(ValueError, match="CSNAP_WEIGHTS"):
        weights.find(TINY, "net")


def test_shipping_an_unchanged_file_keeps_its_entry_and_a_new_one_replaces_it(trained_tiny):
    """Shipping twice (as `make ship-weights` does) keeps the provenance recorded the first time."""
    _, net, shipped = trained_tiny
    weights.ship(TINY, folder=shipped, trained_by={"ae": {"command": "make weights"}})
    again = weights.ship(TINY, folder=shipped, figures={"direct": {"iou50": 2.0}})
    ae_entry = next(e for e in again["files"] if e["kind"] == "ae")
    assert ae_entry["trained_with"]["command"] == "make weights" and again["test_figures"]["tiny"]["direct"]["iou50"] == 2.0
    with torch.no_grad():
        next(net.parameters()).add_(1.0)  # a new network
    weights.save_network(weights.trained_path(TINY, "net"), net, TINY, {"epoch": [1], "time_s": [3.0],
                                                                        "finetune": {"time_s": 2.0}})
    new = weights.ship(TINY, folder=shipped)
    net_entry = next(e for e in new["files"] if e["kind"] == "net")
    assert net_entry["sha256"] == weights.sha256_file(shipped / net_entry["file"])
    assert net_entry["trained_with"]["training_seconds"] == 5.0  # the epochs and the folded steps
    assert next(e for e in new["files"] if e["kind"] == "ae")["trained_with"]["command"] == "make weights"


def test_shipped_files_are_half_precision_and_give_the_same_outputs(trained_tiny):
    ae, net, shipped = trained_tiny
    weights.ship(TINY, folder=shipped)
    entry = weights.shipped_entry(TINY, "net", folder=shipped)
    state = torch.load(shipped / entry["file"], weights_only=True)["model"]
    big = [k for k, v in state.items() if v.is_floating_point() and v.numel() >= weights.HALF_MIN_NUMEL]
    assert big and all(state[k].dtype == torch.float16 for k in big)
    assert all(v.dtype == torch.float32 for v in state.values() if v.is_floating_point() and v.numel() < 1024)
    assert entry["size_bytes"] == (shipped / entry["file"]).stat().st_size
    history = json.loads((shipped / (entry["file"][:-3] + ".history.json")).read_text())
    assert history["time_s"] == [12.5] and entry["trained_with"]["training_seconds"] == 12.5
    loaded, _ = weights.load(TINY, "ae")
    x = torch.rand(2, TINY.ae.n_in_points, 3)
    with torch.no_grad():
        a, b = ae.eval()(x), loaded(x)
    assert loaded.encoder.fc.weight.dtype == torch.float32
    assert torch.allclose(a, b, atol=5e-3), float((a - b).abs().max())


def test_a_damaged_shipped_file_is_a_clear_error(trained_tiny):
    _, _, shipped = trained_tiny
    weights.ship(TINY, folder=shipped)
    entry = weights.shipped_entry(TINY, "net", folder=shipped)
    f = shipped / entry["file"]
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    os.utime(f, ns=(time.time_ns(), time.time_ns() + 1000))
    with pytest.raises(ValueError, match="do not match MANIFEST.json.*git checkout"):
        weights.find(TINY, "net")
    f.unlink()
    with pytest.raises(ValueError, match="missing"):
        weights.find(TINY, "net")


def test_weights_of_another_preset_do_not_load_silently(trained_tiny):
    course = preset("course")
    with pytest.raises(ValueError, match=r"'tiny' at 160x120.*not for 'course' at 320x240"):
        weights.load_network(weights.trained_path(TINY, "net"), course)
    with pytest.raises(ValueError, match="not a CenterSnap network checkpoint"):
        weights.load_network(weights.trained_path(TINY, "ae"), TINY)
    other = TINY.replace(shapes={"n_train": TINY.shapes.n_train + 1})
    with pytest.raises(ValueError, match="trained with configuration tiny/"):
        weights.load_autoencoder(weights.trained_path(TINY, "ae"), other)


def test_corrupt_and_foreign_checkpoints_name_the_file(tmp_path):
    bad = tmp_path / "centersnap_x.partial.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"could not read checkpoint .*partial\.pt.*delete it"):
        weights.load_checkpoint(bad)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ValueError, match=r"foreign\.pt is not a auto-encoder checkpoint .*lacks model"):
        weights.load_autoencoder(foreign)


def test_a_killed_save_leaves_no_orphan_after_the_next_save(tmp_path):
    target = tmp_path / "w.pt"
    orphan = tmp_path / ".w.pt.abc123.tmp"
    orphan.write_bytes(b"half written")
    old = time.time() - 3600
    os.utime(orphan, (old, old))
    weights.save_checkpoint(target, {"x": torch.ones(2)})
    assert target.exists() and not orphan.exists()


def test_missing_weights_say_what_to_run(tmp_data_root, monkeypatch, tmp_path):
    monkeypatch.setattr(weights, "shipped_weights_dir", lambda: tmp_path / "none")
    msg = weights.missing_message(preset("course"))
    assert "make weights" in msg and "AVX2" in msg
    assert "python -m csnap_lib.train --preset tiny" in weights.missing_message(TINY)


def test_the_committed_weights_match_their_manifest():
    """The shipped course weights are in the repository, whole, and are what the course preset loads."""
    manifest = weights.read_manifest()
    course = [e for e in manifest["files"] if e["preset"] == "course"]
    assert sorted(e["kind"] for e in course) == ["ae", "int8", "net"]
    for entry in course:
        weights.verify_shipped(paths.shipped_weights_dir() / entry["file"], entry)
        if entry["kind"] != "int8":
            assert entry["fingerprint"] == weights.fingerprint(preset("course"), entry["kind"])
    int8 = next(e for e in course if e["kind"] == "int8")  # fine-tuned from the shipped network, no other
    assert int8["weights_key"] == quantize.weights_key(weights.load(preset("course"), "net")[0])
    # the float network and auto-encoder in float16 (about 32 MB), the int8 network (about 14 MB)
    assert sum(e["size_bytes"] for e in manifest["files"]) <= 48e6
    figures = manifest["test_figures"]["course"]
    assert set(figures["direct"]) == {"iou50", "5deg5cm", "10deg10cm"} and figures["chamfer_direct"] > 0

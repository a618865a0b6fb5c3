"""Joint training of the network: losses fall, resume is exact, data-parallel ranks stay in sync."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from csnap_lib import dataset, facing, train, weights
from csnap_lib.config import preset

# a small variant of the tiny preset: 8 training scenes, 4 validation scenes
SMALL = preset("tiny").replace(data={"n_train": 8, "n_val": 4, "n_test": 4},
                               net={"batch_size": 4, "warmup_steps": 2, "num_workers": 0, "patience": 100})


def test_training_lowers_every_loss_term(data_root, tmp_path):
    cfg = SMALL.replace(net={"epochs": 12, "lr": 1e-3})
    _, hist = train.train_network(cfg, checkpoint_path=tmp_path / "ck.pt", weights_path=tmp_path / "w.pt",
                                  progress=False)
    terms = [k for k in hist if k.startswith("train_")]
    assert {"train_heatmap", "train_o3d", "train_depth", "train_semantic", "train_rotation", "train_facing"} <= set(terms)
    for k in terms:
        first, last = hist[k][0], min(hist[k][-3:])
        assert last < first, f"{k} did not fall: {first:.4f} -> {last:.4f}"
    assert (tmp_path / "w.pt").exists() and not (tmp_path / "ck.pt").exists()
    model, payload = weights.load_network(tmp_path / "w.pt")
    assert payload["image_size"] == [120, 160]


def test_resume_continues_with_identical_state(data_root, tmp_path):
    cfg = SMALL.replace(net={"epochs": 3})
    full, hist_full = train.train_network(cfg, checkpoint_path=tmp_path / "a.ck", weights_path=tmp_path / "a.pt",
                                          progress=False)
    # interrupted after one epoch, then resumed
    train.train_network(cfg, checkpoint_path=tmp_path / "b.ck", weights_path=tmp_path / "b.pt",
                        stop_after_epochs=1, progress=False)
    ck = weights.load_checkpoint(tmp_path / "b.ck")
    assert ck["state"]["epoch"] == 1 and ck["state"]["step"] == 2
    resumed, hist_resumed = train.train_network(cfg, checkpoint_path=tmp_path / "b.ck",
                                                weights_path=tmp_path / "b.pt", progress=False)
    assert hist_resumed["step"] == hist_full["step"]
    assert np.allclose(hist_resumed["train_total"], hist_full["train_total"], rtol=1e-5)
    a, b = full.state_dict(), resumed.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_max_val_scenes_validates_on_a_subset(data_root, tmp_path, monkeypatch):
    seen = []
    real = train.validate
    monkeypatch.setattr(train.network, "validate", lambda model, loader, *a, **k: seen.append(len(loader.dataset))
                        or real(model, loader, *a, **k))
    cfg = SMALL.replace(net={"epochs": 1})
    train.train_network(cfg, checkpoint_path=tmp_path / "v.ck", weights_path=tmp_path / "v.pt", progress=False,
                        max_val_scenes=2)
    train.train_network(cfg, checkpoint_path=tmp_path / "w.ck", weights_path=tmp_path / "w.pt", progress=False)
    assert seen == [2, 4]
    with pytest.raises(ValueError, match="max_val_scenes"):
        train.train_network(cfg, checkpoint_path=tmp_path / "x.ck", weights_path=tmp_path / "x.pt", progress=False,
                            max_val_scenes=0)


def test_a_checkpoint_of_another_configuration_is_refused(data_root, tmp_path):
    cfg = SMALL.replace(net={"epochs": 2})
    train.train_network(cfg, checkpoint_path=tmp_path / "c.ck", weights_path=tmp_path / "c.pt",
                        stop_after_epochs=1, progress=False)
    with pytest.raises(ValueError, match="another configuration"):
        train.train_network(cfg.replace(net={"lr": 5e-4}), checkpoint_path=tmp_path / "c.ck",
                            weights_path=tmp_path / "c2.pt", progress=False)
    with pytest.raises(ValueError, match="not a CenterSnap network"):
        weights.load_network(weights.trained_path(preset("tiny"), "ae"))


def test_a_share_of_the_samples_keeps_the_clean_input_depth(data_root):
    from csnap_lib import dataset, paths

    dataset.ensure_split(SMALL, "train", progress=False)
    codes = train.latent_codes(SMALL, "train", progress=False)
    root = paths.split_dir(SMALL.name, "train")
    clean = train.NetSamples(root, codes, SMALL, augment=False)

    def noisy_share(p):
        s = train.NetSamples(root, codes, SMALL.replace(net={"p_clean_depth": p}), augment=True)
        same = [np.array_equal(s[k]["input_depth"], clean[int(s.order[k])]["input_depth"]) for k in range(len(s))]
        return 1.0 - float(np.mean(same))

    assert noisy_share(0.0) == 1.0 and noisy_share(1.0) == 0.0
    assert 0.0 < noisy_share(0.5) < 1.0


def test_network_optimiser_is_adam_and_its_state_fits_the_plain_one():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    ref = [p.detach().clone() for p in net.parameters()]
    plain_net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    plain_net.load_state_dict(net.state_dict())
    opt, plain = train.make_adam(net.parameters(), 1e-2), torch.optim.Adam(plain_net.parameters(), lr=1e-2)
    assert isinstance(opt, torch.optim.Adam)
    x = torch.randn(16, 4)
    for _ in range(3):
        for m, o in ((net, opt), (plain_net, plain)):
            o.zero_grad()
            m(x).square().mean().backward()
            o.step()
    for a, b, r in zip(net.parameters(), plain_net.parameters(), ref):
        assert not torch.equal(a, r)  # it trained
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)  # as plain Adam, up to rounding
    plain.load_state_dict(opt.state_dict())  # a checkpoint of one resumes with the other
    opt.load_state_dict(plain.state_dict())


def test_color_jitter_keeps_the_image_plausible(rng):
    img = (rng.uniform(0, 255, size=(24, 32, 3))).astype(np.uint8)
    out = train.color_jitter(img, rng)
    assert out.dtype == np.uint8 and out.shape == img.shape
    assert 0 < np.abs(out.astype(int) - img).mean() < 80
    assert np.array_equal(train.color_jitter(img, np.random.default_rng(3), strength=0.0), img)


def test_data_parallel_ranks_stay_in_sync(data_root, tmp_path):
    """Two CPU processes under torchrun (gloo): after training, every parameter is identical on both."""
    torchrun = Path(sys.executable).with_name("torchrun")
    env = dict(os.environ, CSNAP_DATA=str(data_root), OMP_NUM_THREADS="1")
    cmd = [str(torchrun), "--standalone", "--nproc_per_node", "2", "-m", "csnap_lib.train", "--preset", "tiny",
           "--only", "ae", "net", "--epochs", "1", "--max-steps", "3", "--quick-eval", "0",
           "--sync-report", str(tmp_path / "sync")]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    sums = [(tmp_path / "sync" / f"rank{r}.txt").read_text() for r in range(2)]
    assert sums[0] == sums[1] and len(sums[0].strip()) == 64


def test_quick_pose_figures_score_the_facing_bins_at_the_true_centres():
    from csnap_lib import targets

    cfg = preset("course")
    rng = np.random.default_rng(3)
    scene = targets.toy_scene(rng, 320, 240)  # one object of each category
    batch = targets.stack_targets([targets.build_targets(scene, targets.random_codes(scene["shape_ids"], rng), cfg)])
    angle = torch.nan_to_num(batch["facing"])  # (1, h, w)
    right = torch.log(facing.soft_labels(angle, cfg.net.facing_bins)).permute(0, 3, 1, 2)  # (1, 24, h, w)
    out = {"heatmap": batch["heatmap"], "params": batch["params"], "facing": right}
    fig = train.quick_pose_figures(out, batch, cfg)
    assert fig["n"] >= 6 and fig["found"] == fig["n"] and fig["rot_deg"] < 0.05 * fig["n"]  # float32 rounding
    assert fig["facing_n"] == 3 and fig["facing_deg"] < 0.5 * 3  # camera, laptop, mug: each within 0.5 deg
    wrong = train.quick_pose_figures({**out, "facing": right.roll(12, dims=1)}, batch, cfg)  # half a turn off
    assert wrong["facing_deg"] / wrong["facing_n"] == pytest.approx(180.0, abs=1.0)
    plain = train.quick_pose_figures({k: v for k, v in out.items() if k != "facing"}, batch, cfg)
    assert plain["facing_n"] == 0


def test_the_step_log_and_its_live_panels(data_root, tmp_path):
    """history["steps"] holds each term's mean per log interval; live_loss_panels draws it over a reference."""
    import matplotlib

    matplotlib.use("Agg")
    from csnap_lib.viz import maps as vmaps

    cfg = SMALL.replace(net={"epochs": 2})
    _, hist = train.train_network(cfg, checkpoint_path=tmp_path / "s.ck", weights_path=tmp_path / "s.pt", progress=False)
    log = hist["steps"]
    # an entry every LOG_EVERY steps and at the end of each epoch (hist["step"]: the step count after each epoch)
    expected = sorted(set(range(train.LOG_EVERY, hist["step"][-1] + 1, train.LOG_EVERY)) | set(hist["step"]))
    assert log["step"] == expected and len(hist["step"]) == 2
    assert len(log["total"]) == len(log["step"]) and all(np.isfinite(log["total"]))
    reference = {"step": [25, 50, 100, 3000], "total": [100.0, 60.0, 40.0, 20.0], "heatmap": [1.0, 0.5, 0.3, 0.1]}
    fig = vmaps.live_loss_panels(log, reference, terms=("total", "heatmap", "nope"), max_step=3000)
    axes = fig.axes
    assert [a.get_title() for a in axes] == ["total", "heatmap"]  # unknown terms are left out
    grey = axes[0].lines[0]
    assert list(grey.get_xdata()) == [25, 50, 100, 3000] and axes[0].get_xscale() == "log"
    assert list(axes[0].lines[1].get_xdata()) == log["step"]


def test_the_folded_fine_tuning_trains_the_folded_function_and_ends_in_a_plain_weights_file(data_root, tmp_path):
    """finetune_steps > 0: after the epochs, steps with BatchNorm folded; the file loads as a usual network
    whose BatchNorm layers are identity maps, and its outputs are the folded copy's."""
    from csnap_lib.models.centersnap import fold_batchnorm

    plain, _ = train.train_network(SMALL.replace(net={"epochs": 1}), checkpoint_path=tmp_path / "p.ck",
                                   weights_path=tmp_path / "p.pt", progress=False)
    cfg = SMALL.replace(net={"epochs": 1, "finetune_steps": 5, "finetune_lr": 1e-3})
    tuned, hist = train.train_network(cfg, checkpoint_path=tmp_path / "f.ck", weights_path=tmp_path / "f.pt",
                                      progress=False)
    ft = hist["finetune"]
    assert ft["steps"]["step"] == [5] and np.isfinite(ft["steps"]["total"]).all()
    assert {"val_total", "val_rot_deg"} <= set(ft["val"]) and ft["val_before"]["val_total"] > 0
    assert not any(p.exists() for p in (tmp_path / "f.ck", tmp_path / "f.finetune.ck"))
    loaded, payload = weights.load_network(tmp_path / "f.pt", cfg)
    bns = [m for m in loaded.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert bns and all(torch.all(m.running_var == 1) and torch.all(m.running_mean == 0) for m in bns)
    a, b = plain.state_dict(), loaded.state_dict()
    conv = "backbone.layer1.0.conv1.0.weight"
    assert not torch.allclose(a[conv], b[conv])  # the fine-tuning moved the weights
    x, d = torch.rand(1, 3, 120, 160), torch.rand(1, 1, 120, 160) + 0.5
    with torch.no_grad():
        out, folded_out = loaded(x, d), fold_batchnorm(loaded)(x, d)
    assert all(torch.allclose(out[k], folded_out[k], atol=1e-5) for k in out)
    assert payload["history"]["finetune"]["time_s"] > 0


def test_an_interrupted_fine_tuning_goes_on_from_its_checkpoint(data_root, tmp_path, monkeypatch):
    """Stopped in its second pass over the scenes, the fine-tuning resumes there and ends as an unbroken run."""
    scenes = len(list(dataset.ensure_split(SMALL, "train", progress=False).glob("scene_*.npz")))
    per_pass = scenes // SMALL.net.batch_size
    cfg = SMALL.replace(net={"epochs": 1, "finetune_steps": per_pass + 3, "finetune_lr": 1e-4})
    monkeypatch.setattr(train.network, "FINETUNE_SAVE_EVERY", 1)
    full, hist_full = train.train_network(cfg, checkpoint_path=tmp_path / "a.ck", weights_path=tmp_path / "a.pt",
                                          progress=False)
    real, folded_steps = train.network.network_train_step, []

    def stop_in_the_second_pass(model, *args):
        if not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules()):  # the folded copy
            if len(folded_steps) == per_pass + 1:
                raise KeyboardInterrupt
            folded_steps.append(1)
        return real(model, *args)

    monkeypatch.setattr(train.network, "network_train_step", stop_in_the_second_pass)
    with pytest.raises(KeyboardInterrupt):
        train.train_network(cfg, checkpoint_path=tmp_path / "b.ck", weights_path=tmp_path / "b.pt", progress=False)
    assert weights.load_checkpoint(tmp_path / "b.finetune.ck")["step"] == per_pass + 1
    monkeypatch.setattr(train.network, "network_train_step", real)
    resumed, hist = train.train_network(cfg, checkpoint_path=tmp_path / "b.ck", weights_path=tmp_path / "b.pt",
                                        progress=False)
    assert hist["finetune"]["steps"]["step"] == hist_full["finetune"]["steps"]["step"]
    assert np.allclose(hist["finetune"]["steps"]["total"], hist_full["finetune"]["steps"]["total"], rtol=1e-5)
    a, b = full.state_dict(), resumed.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_network_trained_without_the_fine_tuning_is_fine_tuned_not_retrained(data_root, monkeypatch):
    """train_or_load finds the same recipe's weights without fine-tuning and runs the folded steps alone."""
    monkeypatch.setenv(weights.CHOICE_ENV, "trained")
    base_cfg = SMALL.replace(net={"epochs": 1, "seed": 7})
    train.train_or_load(base_cfg, "net", allow_training=True, progress=False)
    cfg = base_cfg.replace(net={"finetune_steps": 3})
    assert weights.fingerprint(cfg, "net") != weights.fingerprint(base_cfg, "net")
    epochs = []
    monkeypatch.setattr(train.network, "_train_epoch", lambda *a, **k: epochs.append(1))  # no epoch may run
    model = train.train_or_load(cfg, "net", allow_training=True, progress=False)
    assert not epochs and model.weights_file == weights.trained_path(cfg, "net")
    payload = weights.load_checkpoint(weights.trained_path(cfg, "net"))
    ft = payload["history"]["finetune"]
    assert ft["from"]["file"] == weights.trained_path(base_cfg, "net").name and ft["steps"]["step"] == [3]
    assert payload["history"]["epoch"] == [1]  # the base network's own history stays

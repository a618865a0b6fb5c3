"""Trained weights: where they live, which file loads, how files are checked (notebooks 04 and 07).

Two folders hold weights of the auto-encoder (``"ae"``) and the CenterSnap network (``"net"``):

* **shipped**: ``data_small/weights/`` in the repository, committed. The course's trained models, stored in
  half precision, with ``MANIFEST.json``: each file's sha256, size, the preset and configuration fingerprint
  it belongs to, how it was trained and its test figures. Loading checks the sha256.
* **trained**: ``<data root>/trained/`` (git-ignored). What ``make weights`` and ``train.train_or_load`` write.

:func:`find` picks the file to load. By default (``CSNAP_WEIGHTS`` unset or ``shipped``) the shipped file
of the same preset and fingerprint comes first, then a trained one. ``CSNAP_WEIGHTS=trained`` uses only the
weights you trained. A preset with no shipped weights (``tiny``) always uses trained ones.

A checkpoint records the fingerprint and image size it was trained with; loading it under another
configuration is an error that names both. ``python -m csnap_lib.weights ship`` replaces the shipped files
and the manifest with the trained ones; ``--figures JSON`` records the test figures of an evaluation of them
(``make ship-weights`` runs the three steps).
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import pickle
import subprocess
import sys
import time
from pathlib import Path

import torch

from . import geometry
from .cli import UserError
from .config import Config, preset
from .models.autoencoder import PointCloudAE, build_autoencoder
from .models.centersnap import CenterSnap, prepare_model
from .paths import REPO_ROOT, shipped_weights_dir, weights_dir
from .utils import atomic_write, cpu_info

KINDS = ("ae", "net")
AE_SECTIONS = ("ae", "shapes")  # the configuration sections the auto-encoder's weights depend on
NET_SECTIONS = ("net", "ae", "shapes", "data", "render")  # what the network's weights depend on
CHOICE_ENV = "CSNAP_WEIGHTS"
CHOICES = ("shipped", "trained")
MANIFEST_NAME = "MANIFEST.json"
HALF_MIN_NUMEL = 1024  # tensors at least this large are shipped in float16; smaller ones stay float32


# ---- paths and the loading order -------------------------------------------------------------------


def fingerprint(cfg: Config, kind: str) -> str:
    """The configuration fingerprint that weights of ``kind`` (``"ae"`` or ``"net"``) are keyed by."""
    _check_kind(kind)
    return cfg.fingerprint(*(AE_SECTIONS if kind == "ae" else NET_SECTIONS))


def file_name(cfg: Config, kind: str) -> str:
    """``autoencoder_<preset>_<fingerprint>.pt`` or ``centersnap_<preset>_<fingerprint>.pt``."""
    stem = "autoencoder" if kind == "ae" else "centersnap"
    return f"{stem}_{cfg.name}_{fingerprint(cfg, kind)}.pt"


def trained_path(cfg: Config, kind: str) -> Path:
    """Where training writes weights of ``kind``: ``<data root>/trained/<file_name>`` (notebook 04)."""
    return weights_dir() / file_name(cfg, kind)


def checkpoint_path(cfg: Config, kind: str) -> Path:
    """The in-progress (resumable) training state beside the trained weights; removed when training ends."""
    p = trained_path(cfg, kind)
    return p.with_name(p.stem + ".partial.pt")


def choice() -> str:
    """Which weights load first: ``$CSNAP_WEIGHTS`` (``shipped``, the default, or ``trained``)."""
    value = os.environ.get(CHOICE_ENV, "").strip().lower() or "shipped"
    if value not in CHOICES:
        raise ValueError(f"{CHOICE_ENV}={os.environ.get(CHOICE_ENV)!r}: expected one of {', '.join(CHOICES)}")
    return value


def manifest_path(folder=None) -> Path:
    """``MANIFEST.json`` of the shipped weights (or of ``folder``)."""
    return Path(folder or shipped_weights_dir()) / MANIFEST_NAME


def read_manifest(folder=None) -> dict:
    """The shipped weights' manifest as a dict; ``{"files": []}`` when there is none."""
    path = manifest_path(folder)
    if not path.exists():
        return {"files": []}
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON ({exc}); restore it with `git checkout -- {_rel(path)}`") from exc
    if not isinstance(data, dict) or not isinstance(data.get("files"), list):
        raise ValueError(f"{path} has no 'files' list; restore it with `git checkout -- {_rel(path)}`")
    return data


def shipped_entry(cfg: Config, kind: str, folder=None) -> dict | None:
    """The manifest entry of the shipped weights of ``kind`` for ``cfg`` (same preset and fingerprint), or None."""
    fp = fingerprint(cfg, kind)
    for entry in read_manifest(folder)["files"]:
        if entry.get("kind") == kind and entry.get("preset") == cfg.name and entry.get("fingerprint") == fp:
            return entry
    return None


def sha256_file(path) -> str:
    """The sha256 hex digest of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


_VERIFIED: dict = {}  # (path, size, mtime) -> sha256 already checked in this process


def verify_shipped(path, entry: dict) -> Path:
    """Check a shipped file against its manifest entry (size and sha256); a clear ``ValueError`` if not."""
    path = Path(path)
    restore = f"restore it with `git checkout -- {_rel(path)}` or train your own with `make weights`"
    if not path.exists():
        raise ValueError(f"shipped weights {path.name} are listed in {MANIFEST_NAME} but missing; {restore}")
    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns)
    if _VERIFIED.get(key) == entry.get("sha256"):
        return path
    if st.st_size < 1024 and path.read_bytes().startswith(b"version https://git-lfs"):
        raise ValueError(f"{path.name} is a Git LFS pointer, not the weights; run `git lfs pull` or {restore}")
    digest = sha256_file(path)
    if digest != entry.get("sha256"):
        raise ValueError(f"shipped weights {path.name} do not match {MANIFEST_NAME}: sha256 {digest[:12]}... "
                         f"instead of {str(entry.get('sha256'))[:12]}... (damaged or replaced); {restore}")
    _VERIFIED[key] = digest
    return path


def find(cfg: Config, kind: str) -> tuple[Path, str] | None:
    """The weights file of ``kind`` to load for ``cfg`` and where it comes from (``"shipped"``/``"trained"``).

    Order: with ``CSNAP_WEIGHTS=trained`` only the trained file; otherwise the shipped file of the same
    preset and fingerprint (sha256 checked), else the trained file. ``None`` when neither exists.
    """
    _check_kind(kind)
    if choice() == "shipped":
        entry = shipped_entry(cfg, kind)
        if entry is not None:
            return verify_shipped(shipped_weights_dir() / entry["file"], entry), "shipped"
    path = trained_path(cfg, kind)
    return (path, "trained") if path.exists() else None


def missing_message(cfg: Config, kinds=KINDS) -> str | None:
    """``None`` when weights of every kind in ``kinds`` can be found for ``cfg``, else what to run (one line)."""
    missing = [k for k in kinds if find(cfg, k) is None]
    if not missing:
        return None
    what = " and ".join({"ae": "auto-encoder", "net": "network"}[k] for k in missing)
    where = "your trained weights (CSNAP_WEIGHTS=trained)" if choice() == "trained" else "weights"
    if cfg.name == "course":
        how = "`make weights` (under an hour on a CPU with AMX-BF16, about 100 min on an AVX2-only CPU)"
    elif cfg.name == "tiny":
        how = "`python -m csnap_lib.train --preset tiny` (under a minute)"
    else:
        how = f"`python -m csnap_lib.train --preset {cfg.name}` (a GPU is advised)"
    return f"no {where} of the {what} for preset {cfg.name!r}; train them with {how}"


def missing_kinds(cfg: Config, kinds=KINDS) -> list[str]:
    """The kinds in ``kinds`` (``"ae"``, ``"net"``) for which :func:`find` finds no weights for ``cfg``."""
    return [k for k in kinds if find(cfg, k) is None]


def require(cfg: Config, kinds=KINDS, note: str = "") -> None:
    """Raise ``cli.UserError`` (one line) when weights of ``kinds`` cannot be found (the shipped ones, else
    yours); the message says what to run and how long it takes. Commands call it before they start."""
    if missing_kinds(cfg, kinds):
        raise UserError(f"no trained weights: {note}{missing_message(cfg, tuple(kinds))}")


def describe(cfg: Config) -> str:
    """One line saying which weights files a preset loads, e.g. for a notebook's setup cell."""
    parts = []
    for kind in KINDS:
        found = find(cfg, kind)
        parts.append(f"{kind}: {found[1]} {found[0].name}" if found else f"{kind}: none")
    return f"weights for preset {cfg.name!r} ({CHOICE_ENV}={choice()}): " + ", ".join(parts)


def shipped_history(cfg: Config) -> dict | None:
    """The training history of the shipped network of ``cfg`` (``<file stem>.history.json``), or None (notebook 07).

    Per-epoch lists (``epoch``, ``step``, ``train_*``, ``val_*``, ``time_s``) and ``steps``, the per-step log:
    ``{"step": [...], term: [mean since the previous entry, ...]}``.
    """
    entry = shipped_entry(cfg, "net")
    if entry is None:
        return None
    path = shipped_weights_dir() / (entry["file"][:-3] + ".history.json")
    return json.loads(path.read_text()) if path.exists() else None


# ---- reading and writing checkpoints ---------------------------------------------------------------


def save_checkpoint(path, payload: dict) -> Path:
    """``torch.save`` a dictionary of tensors and plain values atomically (temp file, then rename).

    Temporary files left beside ``path`` by a save that was killed are removed first.
    """
    path = Path(path)
    remove_orphans(path)
    with atomic_write(path) as f:
        torch.save(payload, f)
    return path


def remove_orphans(path, older_than_s: float = 60.0) -> list[Path]:
    """Delete temporary files of ``path`` (``.<name>.*.tmp``) older than ``older_than_s``; returns them."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    now, gone = time.time(), []
    for tmp in path.parent.glob(f".{path.name}.*.tmp"):
        try:
            if now - tmp.stat().st_mtime > older_than_s:
                tmp.unlink()
                gone.append(tmp)
        except FileNotFoundError:  # another process finished or removed it meanwhile
            pass
    return gone


def load_checkpoint(path) -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` with ``torch.load(weights_only=True)``.

    A missing, truncated or foreign file raises a ``ValueError`` that names it and says what to do.
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, pickle.UnpicklingError) as exc:
        raise ValueError(f"could not read checkpoint {path} ({type(exc).__name__}: {str(exc)[:120]}); "
                         f"delete it and train again (`make weights`)") from exc
    if not isinstance(payload, dict):
        raise ValueError(f"{path} holds a {type(payload).__name__}, not a course checkpoint; delete it and train again")
    return payload


def require_keys(payload: dict, keys, path, what: str) -> dict:
    """``payload`` if it has every key in ``keys``, else a ``ValueError`` naming the file and what to do."""
    missing = [k for k in keys if k not in payload]
    if missing:
        raise ValueError(f"{path} is not a {what} (it lacks {', '.join(missing)}); delete it and train again")
    return payload


def load_state_checked(model: torch.nn.Module, state: dict, source: str = "checkpoint") -> torch.nn.Module:
    """``model.load_state_dict(state)`` with one clear ``ValueError`` when the weights do not fit (notebook 04).

    The message lists the missing and unexpected parameter names and every shape mismatch. Half-precision
    tensors (shipped weights) are cast to the model's dtype by ``load_state_dict``.
    """
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = [f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
             for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or wrong:
        lines = [f"{source} does not fit {type(model).__name__}:"]
        if missing:
            lines.append(f"  missing from the checkpoint: {missing[:8]}{' ...' if len(missing) > 8 else ''}")
        if unexpected:
            lines.append(f"  not in the model: {unexpected[:8]}{' ...' if len(unexpected) > 8 else ''}")
        lines += [f"  shape mismatch {w}" for w in wrong[:8]]
        raise ValueError("\n".join(lines))
    model.load_state_dict(state)
    return model


def provenance() -> dict:
    """How a model is being trained: command, commit, CPU, date (stored in its checkpoint)."""
    return {"command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv else "",
            "commit": git_commit(), "cpu": cpu_info(), "date": datetime.date.today().isoformat()}


def git_commit() -> str | None:
    """The repository's current commit (short hash), or None outside a git checkout."""
    try:
        out = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def save_autoencoder(path, model: PointCloudAE, cfg: Config, history: dict | None = None) -> Path:
    """Save trained auto-encoder weights with their hyper-parameters and loss history, atomically (notebook 04)."""
    history = history or {}
    return save_checkpoint(path, {
        "kind": "autoencoder", "model": model.state_dict(), "hparams": model.hparams(), "preset": cfg.name,
        "fingerprint": fingerprint(cfg, "ae"), "provenance": provenance(),
        "loss": torch.tensor(history.get("loss", []), dtype=torch.float32),
        "lr": torch.tensor(history.get("lr", []), dtype=torch.float32),
        "seconds": float(history.get("seconds", 0.0))})


def load_autoencoder(path, cfg: Config | None = None) -> tuple[PointCloudAE, dict]:
    """Load weights saved by :func:`save_autoencoder`: ``(model in eval mode, history)`` (notebook 04).

    With ``cfg`` the stored hyper-parameters and fingerprint must match ``cfg``; otherwise, or when the
    file is not an auto-encoder checkpoint, a ``ValueError`` says what differs.
    """
    ck = require_keys(load_checkpoint(path), ("model", "hparams"), path, "auto-encoder checkpoint")
    hp = dict(ck["hparams"])
    if cfg is not None:
        want = build_autoencoder(cfg.ae).hparams()
        diff = {k: (hp.get(k), v) for k, v in want.items() if hp.get(k) != v}
        if diff:
            raise ValueError(f"{path} does not fit the auto-encoder of preset {cfg.name!r}: "
                             + ", ".join(f"{k} is {a} in the checkpoint but {b} in the config"
                                         for k, (a, b) in diff.items()))
        stored = ck.get("fingerprint")
        if stored is not None and stored != fingerprint(cfg, "ae"):
            raise ValueError(f"{path} was trained with configuration {ck.get('preset')}/{stored}, not "
                             f"{cfg.name}/{fingerprint(cfg, 'ae')} (preset/fingerprint); train it for this one")
    model = PointCloudAE(**hp)
    load_state_checked(model, ck["model"], f"checkpoint {path}")
    history = {"loss": ck["loss"].tolist() if "loss" in ck else [], "lr": ck["lr"].tolist() if "lr" in ck else [],
               "seconds": float(ck.get("seconds", 0.0))}
    return model.eval(), history


def save_network(path, model, cfg: Config, history: dict | None = None) -> Path:
    """Write the network's weights with its configuration and training history atomically (notebook 07)."""
    state = (model.module if hasattr(model, "module") else model).state_dict()
    return save_checkpoint(path, {
        "kind": "centersnap", "model": {k: v.detach().cpu().contiguous() for k, v in state.items()},
        "config": cfg.to_dict(), "fingerprint": fingerprint(cfg, "net"), "image_size": list(cfg.image_size),
        "K": torch.tensor(geometry.intrinsics_of(cfg)),
        "provenance": provenance(), "history": history or {}})


def load_network(path, cfg: Config | None = None, device=None):
    """Load weights written by :func:`save_network` into a fresh model; returns ``(model, payload)`` (notebook 07).

    With ``cfg`` the checkpoint's fingerprint and image size must be ``cfg``'s: weights of another preset
    (say ``tiny`` at 160x120 under ``course``) are an error that names both, never silently run.
    """
    payload = load_checkpoint(path)
    if payload.get("kind") != "centersnap":
        raise ValueError(f"{path} is not a CenterSnap network checkpoint (kind {payload.get('kind')!r}); "
                         f"delete it and train again")
    require_keys(payload, ("model", "config"), path, "CenterSnap network checkpoint")
    if cfg is None:
        cfg = preset(payload["config"]["name"])
    else:
        size, stored = tuple(payload.get("image_size") or ()), payload.get("fingerprint")
        if (size and size != tuple(cfg.image_size)) or (stored is not None and stored != fingerprint(cfg, "net")):
            raise ValueError(
                f"{Path(path).name} was trained for preset {payload['config'].get('name')!r} at {size[1]}x{size[0]} "
                f"(fingerprint {stored}), not for {cfg.name!r} at {cfg.image_size[1]}x{cfg.image_size[0]} "
                f"(fingerprint {fingerprint(cfg, 'net')}); load it with its own preset or train one for this")
    model = CenterSnap(cfg)
    load_state_checked(model, payload["model"], source=str(path))
    return prepare_model(model, device).eval(), payload


def load(cfg: Config, kind: str, device=None):
    """The model of ``kind`` for ``cfg`` from the file :func:`find` picks; a ``FileNotFoundError`` if none.

    ``"ae"`` gives ``(PointCloudAE, history)``, ``"net"`` gives ``(CenterSnap, payload)``.
    """
    found = find(cfg, kind)
    if found is None:
        raise FileNotFoundError(missing_message(cfg, (kind,)))
    return load_autoencoder(found[0], cfg) if kind == "ae" else load_network(found[0], cfg, device)


# ---- shipping ------------------------------------------------------------------------------------


def half_state(state: dict) -> dict:
    """A copy of a state dict with floating tensors of at least ``HALF_MIN_NUMEL`` values in float16."""
    return {k: (v.half() if v.is_floating_point() and v.numel() >= HALF_MIN_NUMEL else v).contiguous()
            for k, v in state.items()}


def ship(cfg: Config, folder=None, figures: dict | None = None, trained_by: dict | None = None,
         kinds=KINDS) -> dict:
    """Copy the trained weights of ``cfg`` into the shipped folder in half precision and write the manifest.

    Replaces the preset's entries in ``MANIFEST.json`` (other presets' entries stay) and writes the
    network's training history beside it as ``<network file stem>.history.json``. ``figures`` (the
    headline test figures) and ``trained_by`` (overrides of the recorded provenance) go into the entries.
    ``kinds`` ships only some of the models (the others' entries stay). A file that ships unchanged (same
    sha256) keeps its entry, so its recorded provenance stays. Returns the manifest.
    """
    folder = Path(folder or shipped_weights_dir())
    manifest = read_manifest(folder)
    previous = {(e.get("preset"), e.get("kind")): e for e in manifest["files"]}
    entries = [e for e in manifest["files"] if e.get("preset") != cfg.name or e.get("kind") not in kinds]
    if "net" in kinds:  # int8 weights fine-tuned from the old network belong to it alone
        entries = [e for e in entries if e.get("preset") != cfg.name or e.get("kind") != "int8"]
    for kind in kinds:
        src = trained_path(cfg, kind)
        if not src.exists():
            raise FileNotFoundError(f"no trained {kind} weights to ship at {src}; run `make weights` first")
        payload = load_checkpoint(src)
        payload["model"] = half_state(payload["model"])
        dst = save_checkpoint(folder / file_name(cfg, kind), payload)
        same = previous.get((cfg.name, kind))
        if same is not None and same.get("sha256") == sha256_file(dst) and kind not in (trained_by or {}):
            entries.append(same)
            continue
        prov = {**(payload.get("provenance") or {}), **(trained_by or {}).get(kind, {})}
        if kind == "ae":
            seconds = float(payload.get("seconds", 0.0))
        else:
            hist = payload.get("history") or {}
            seconds = float(hist["time_s"][-1]) if hist.get("time_s") else None
            if seconds is not None and "finetune" in hist:  # the folded fine-tuning's minutes too
                seconds += float(hist["finetune"].get("time_s", 0.0))
            with atomic_write(folder / (dst.stem + ".history.json"), "w") as f:
                json.dump(hist, f)
                f.write("\n")
        entries.append({"file": dst.name, "kind": kind, "preset": cfg.name, "fingerprint": fingerprint(cfg, kind),
                        "sha256": sha256_file(dst), "size_bytes": dst.stat().st_size,
                        "dtype": f"float16 for tensors of {HALF_MIN_NUMEL}+ values, float32 otherwise",
                        "trained_with": {**prov, "training_seconds": seconds}})
    test_figures = {k: v for k, v in manifest.get("test_figures", {}).items() if k != cfg.name}
    if figures:  # figures of other files never stay beside new ones
        test_figures[cfg.name] = figures
    manifest = {"about": "The course's shipped weights (see csnap_lib/weights.py); loading checks each sha256.",
                "files": entries, "test_figures": test_figures}
    return write_manifest(manifest, folder)


def write_manifest(manifest: dict, folder=None) -> dict:
    """Write ``manifest`` as ``MANIFEST.json`` of the shipped folder (or of ``folder``), atomically, its files
    sorted by preset and kind; returns it. ``ship`` and ``train.int8.ship`` write through it."""
    manifest = {**manifest, "files": sorted(manifest["files"], key=lambda e: (e["preset"], e["kind"]))}
    with atomic_write(manifest_path(folder), "w") as f:
        json.dump(manifest, f, indent=2, sort_keys=True)
        f.write("\n")
    return manifest


def headline_figures(results: dict, preset_name: str, split: str = "test") -> dict:
    """The manifest's figures from an evaluation result (``evaluate.evaluate_network`` or its JSON)."""
    keys = ("iou50", "5deg5cm", "10deg10cm")
    return {"split": split, "scenes": results.get("timing", {}).get("scenes"),
            "direct": {k: results["direct"][k] for k in keys}, "refined": {k: results["refined"][k] for k in keys},
            "chamfer_direct": results["reconstruction"]["chamfer_mean"],
            "chamfer_refined": results["reconstruction_refined"]["chamfer_mean"],
            "command": f"python -m csnap_lib.evaluate --preset {preset_name} --split {split} --json PATH"}


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")


def _rel(path: Path) -> str:
    path = Path(path).resolve()
    return str(path.relative_to(REPO_ROOT)) if path.is_relative_to(REPO_ROOT) else str(path)


# ---- command line (keep this section last) --------------------------------------------------------


def main(argv=None) -> int:
    """``python -m csnap_lib.weights {show,verify,ship}``: list, check or replace the shipped weights."""
    parser = argparse.ArgumentParser(prog="python -m csnap_lib.weights", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("show", help="which weights files each preset loads").add_argument("--preset", default=None)
    sub.add_parser("verify", help="check every shipped file against MANIFEST.json")
    s = sub.add_parser("ship", help="replace the shipped weights of a preset with your trained ones")
    s.add_argument("--preset", default="course")
    s.add_argument("--figures", type=Path, help="record the test figures of this `evaluate --json` file "
                                                  "(default: ship without figures)")
    s.add_argument("--only", nargs="+", choices=KINDS, default=list(KINDS), help="models to ship (default: both)")
    s.add_argument("--trained-by", type=json.loads, default=None,
                   help='JSON overrides of the recorded provenance, e.g. \'{"net": {"commit": "abc1234"}}\'')
    args = parser.parse_args(argv)
    try:
        if args.command == "ship" and args.figures is not None and set(args.only) != set(KINDS):
            raise ValueError("--figures describe both models: ship both (leave out --only)")
        if args.command == "show":
            names = [args.preset] if args.preset else ["tiny", "course", "paper"]
            for name in names:
                print(describe(preset(name)))
        elif args.command == "verify":
            for entry in read_manifest()["files"]:
                verify_shipped(shipped_weights_dir() / entry["file"], entry)
                print(f"ok  {entry['file']}  sha256 {entry['sha256'][:12]}...  {entry['size_bytes'] / 1e6:.1f} MB")
        else:
            cfg = preset(args.preset)
            figures = headline_figures(json.loads(args.figures.read_text()), cfg.name) if args.figures else None
            manifest = ship(cfg, figures=figures, trained_by=args.trained_by, kinds=tuple(args.only))
            for entry in manifest["files"]:
                print(f"shipped {entry['file']} ({entry['size_bytes'] / 1e6:.1f} MB, sha256 {entry['sha256'][:12]}...)")
            print(f"wrote {manifest_path()}")
            if figures is None:
                print("shipped without test figures: evaluate the shipped files with `python -m csnap_lib.evaluate "
                      f"--preset {cfg.name} --split test --json PATH`, then run `ship --figures PATH` again")
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

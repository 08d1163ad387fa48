"""Converted weights on disk: one sub-directory per model inside a weights directory.

Format (documented in the README): ``WEIGHTS_DIR/NAME/params.npz`` holds every parameter as a float32 array under its
'/'-joined Flax path (read with ``allow_pickle=False``), and ``WEIGHTS_DIR/NAME/model.json`` records the model kind,
its config, the source checkpoint and its sha256, and the jaxface version that converted it.
"""

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_VERSION = 1


class WeightsError(ValueError):
    """A weights directory or a converted model in it is missing or unusable."""


def default_weights_dir() -> Path:
    """``$JAXFACE_WEIGHTS`` if set, else the per-user cache ``$XDG_CACHE_HOME/jaxface/weights`` (``~/.cache/...``)."""
    env = os.environ.get("JAXFACE_WEIGHTS")
    if env:
        return Path(env)
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(cache) / "jaxface" / "weights"


def flatten_params(tree: dict, prefix: str = "") -> dict[str, np.ndarray]:
    flat = {}
    for key, value in tree.items():
        path = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(value, dict):
            flat.update(flatten_params(value, path))
        else:
            flat[path] = np.asarray(value)
    return flat


def unflatten_params(flat: dict[str, Any]) -> dict:
    tree: dict = {}
    for path, value in flat.items():
        node = tree
        *parents, leaf = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return tree


def save_model(
    weights_dir: str | Path, name: str, kind: str, params: dict, config: dict, meta: dict
) -> Path:
    """Write ``weights_dir/name`` atomically (a temporary sibling renamed into place)."""
    weights_dir = Path(weights_dir)
    if weights_dir.exists() and not weights_dir.is_dir():
        raise WeightsError(f"weights directory {weights_dir} is a file, expected a directory")
    weights_dir.mkdir(parents=True, exist_ok=True)
    target = weights_dir / name
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=weights_dir))
    try:
        np.savez(
            tmp / "params.npz",
            **{k: v.astype(np.float32) for k, v in flatten_params(params).items()},
        )
        record = {
            "format_version": FORMAT_VERSION,
            "kind": kind,
            "name": name,
            "config": config,
            **meta,
        }
        (tmp / "model.json").write_text(json.dumps(record, indent=2, sort_keys=True))
        if target.exists():
            shutil.rmtree(target)
        os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


def list_models(weights_dir: str | Path) -> dict[str, str]:
    """name -> kind of every converted model in a weights directory."""
    out = {}
    weights_dir = Path(weights_dir)
    if weights_dir.is_dir():
        for sub in sorted(weights_dir.iterdir()):
            meta = sub / "model.json"
            if meta.is_file():
                try:
                    out[sub.name] = json.loads(meta.read_text()).get("kind", "?")
                except (OSError, ValueError):
                    out[sub.name] = "unreadable"
    return out


def load_model(
    weights_dir: str | Path, name: str, kind: str | tuple[str, ...] | None = None
) -> tuple[dict, dict]:
    """Read ``weights_dir/name``: (params as a nested dict of numpy arrays, the model.json record)."""
    weights_dir = Path(weights_dir)
    kinds = (kind,) if isinstance(kind, str) else kind
    if not weights_dir.is_dir():
        raise WeightsError(
            f"weights directory {weights_dir} does not exist; convert the checkpoints first with "
            f"`python -m weights_convert all ../shared/weights {weights_dir}` (or pass --weights)"
        )
    folder = weights_dir / name
    meta_path, params_path = folder / "model.json", folder / "params.npz"
    if not meta_path.is_file() or not params_path.is_file():
        available = list_models(weights_dir)
        raise WeightsError(
            f"no converted model {name!r} in {weights_dir} (found: {available or 'nothing'}); convert one with "
            f"`python -m weights_convert {kinds[0] if kinds else '<kind>'} CHECKPOINT {weights_dir} --name {name}`"
        )
    try:
        meta = json.loads(meta_path.read_text())
    except ValueError as exc:
        raise WeightsError(f"{meta_path}: unreadable model record ({exc})") from exc
    if kinds and meta.get("kind") not in kinds:
        raise WeightsError(
            f"{folder} holds a {meta.get('kind')!r} model, expected {' or '.join(kinds)}"
        )
    try:
        with np.load(params_path, allow_pickle=False) as data:
            flat = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise WeightsError(f"{params_path}: unreadable parameters ({exc})") from exc
    return unflatten_params(flat), meta

"""The job's checkpoint format and fingerprint: what ``--resume`` verifies before it continues."""

import hashlib
import json
import math
import os
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

import jaxface
from jaxface.video import (
    IMAGE_SUFFIXES,
)

if TYPE_CHECKING:  # the job loop is driven by the facade and never imports it
    from jaxface.job.engine import Engine


CHECKPOINT_MAGIC = b"JAXFACE-CHECKPOINT 2\n"
CHECKPOINT_FORMAT = 2
# checkpoint files of jaxface before format 2 (two files renamed one after the other); recognised, never resumed
LEGACY_CHECKPOINT_FILES = (
    "checkpoint.json",
    "tracker.npz",
    "checkpoint.tmp.json",
    "tracker.tmp.npz",
)


def tag_nonfinite(obj):
    """Checkpoint JSON keeps NaN/inf exactly (as tagged objects) and stays strict JSON."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return {"__float__": repr(obj)}
    if isinstance(obj, dict):
        return {k: tag_nonfinite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [tag_nonfinite(v) for v in obj]
    return obj


def untag_nonfinite(d: dict):
    return float(d["__float__"]) if set(d) == {"__float__"} else d


def checkpoint_problem(data: bytes) -> str | None:
    """What is wrong with the bytes of a checkpoint file, or None (magic line, then sha256 line, then payload)."""
    head = len(CHECKPOINT_MAGIC)
    if not data.startswith(CHECKPOINT_MAGIC):
        return f"does not start with {CHECKPOINT_MAGIC!r} ({len(data)} bytes)"
    digest, payload = data[head : head + 64], data[head + 65 :]
    if data[head + 64 : head + 65] != b"\n":
        return "no sha256 line"
    actual = hashlib.sha256(payload).hexdigest().encode("ascii")
    if actual != digest:
        return f"sha256 of the contents is {actual[:12].decode()}..., the file says {digest[:12].decode(errors='replace')}..."
    return None


def listing(names: list[str], limit: int = 5) -> str:
    return ", ".join(names[:limit]) + (
        f" and {len(names) - limit} more" if len(names) > limit else ""
    )


def differences(old, new, prefix: str = "") -> list[str]:
    """Human-readable differences between two JSON values (checkpoint fingerprint against this job's)."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for key in sorted(set(old) | set(new), key=str):
            out += differences(
                old.get(key), new.get(key), f"{prefix}.{key}" if prefix else str(key)
            )
        return out
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        out = []
        for k, (a, b) in enumerate(zip(old, new)):
            out += differences(a, b, f"{prefix}[{k}]")
        return out
    if old != new:
        return [f"{prefix or 'fingerprint'}: checkpoint {_short(old)}, now {_short(new)}"]
    return []


def _short(value) -> str:
    text = json.dumps(value, default=str)
    return text if len(text) <= 80 else text[:77] + "..."


def gallery_content_sha256(gallery) -> str | None:
    """sha256 of what a gallery matches against (names, owners, embeddings, threshold): unchanged by copying the file."""
    if gallery is None:
        return None
    emb, owners, names = gallery.embeddings()
    h = hashlib.sha256()
    h.update(
        json.dumps([list(names), float(gallery.threshold), gallery.identity], default=str).encode()
    )
    h.update(np.ascontiguousarray(owners, "<i4").tobytes())
    h.update(np.ascontiguousarray(emb, "<f4").tobytes())
    return h.hexdigest()


def describe_input(item, name: str) -> dict:
    """What a camera input is, for the resume fingerprint: a file's size and mtime, a frame folder's files."""
    # an opened source that describes itself (a frame range of a camera: jaxface.scale.segments.RangeSource)
    if hasattr(item, "fingerprint"):
        return item.fingerprint(name)
    if not isinstance(item, (str, Path)):
        first = np.asarray(item[0]) if len(item) else np.zeros(0)
        return {"name": name, "kind": "array", "frames": len(item), "shape": list(first.shape)}
    path = os.path.abspath(str(item))
    try:
        st = os.stat(path)
    except OSError as exc:
        return {"name": name, "path": path, "kind": "missing", "error": exc.strerror}
    if not os.path.isdir(path):
        return {
            "name": name,
            "path": path,
            "kind": "file",
            "size": st.st_size,
            "mtime_ns": st.st_mtime_ns,
        }
    h, count, total = hashlib.sha256(), 0, 0
    for entry in sorted(os.scandir(path), key=lambda e: e.name):
        if entry.is_file() and os.path.splitext(entry.name)[1].lower() in IMAGE_SUFFIXES:
            est = entry.stat()
            h.update(
                f"{entry.name}\0{est.st_size}\0{est.st_mtime_ns}\n".encode(
                    "utf-8", "surrogateescape"
                )
            )
            count, total = count + 1, total + est.st_size
    return {
        "name": name,
        "path": path,
        "kind": "frames",
        "files": count,
        "bytes": total,
        "sha256": h.hexdigest(),
    }


def pipeline_metadata(pipe: "Engine") -> dict:
    """What the job records of its pipeline (config, threshold, weights, gallery)."""
    return {
        "config": asdict(pipe.config),
        "threshold": pipe.threshold,
        "detector": {
            "name": pipe.detector.meta.get("name"),
            "source": pipe.detector.meta.get("source_checkpoint"),
            "sha256": pipe.detector.meta.get("source_sha256"),
        },
        "recognizer": pipe.recognizer.identity,
        "gallery": None if pipe.gallery is None else str(pipe.gallery.path),
    }


def job_fingerprint(pipe: "Engine", inputs: list, names: list[str], fps) -> dict:
    """Everything that decides a job's output: inputs (sizes, mtimes), config, threshold, gallery content, weights,
    jaxface version. ``--resume`` refuses a checkpoint whose fingerprint differs."""

    md = pipeline_metadata(pipe)
    return {
        "jaxface": jaxface.__version__,
        "inputs": [describe_input(i, n) for i, n in zip(inputs, names)],
        "fps": fps,
        "config": md["config"],
        "threshold": md["threshold"],
        "gallery_sha256": gallery_content_sha256(pipe.gallery),
        "detector_sha256": md["detector"]["sha256"],
        "recognizer": md["recognizer"],
    }

import atexit
import os
import shutil
import tempfile

import jax
import pytest

from jaxface._shared import shared_dir, shared_path

jax.config.update("jax_default_matmul_precision", "highest")

# The commands' persistent compilation cache goes to one folder per test session (shared by the subprocesses the
# tests start, removed at exit), never to the user's own cache; a test that checks the cache sets its own folder.
if "JAXFACE_CACHE" not in os.environ:
    _session_cache = tempfile.mkdtemp(prefix="jaxface_test_cache_")
    os.environ["JAXFACE_CACHE"] = _session_cache
    atexit.register(shutil.rmtree, _session_cache, ignore_errors=True)


def require_shared(*parts: str):
    """Return a path inside ../shared (or $JAXFACE_SHARED), skipping the test with a reason if absent."""
    root = shared_dir()
    if root is None:
        pytest.skip("shared data folder not found (set JAXFACE_SHARED or place it at ../shared)")
    path = shared_path(*parts)
    if path is None:
        pytest.skip(f"{'/'.join(parts)} not found in {root}")
    return path


@pytest.fixture
def shared():
    return require_shared


@pytest.fixture(scope="session")
def weights_dir(tmp_path_factory):
    """Every checkpoint in ../shared/weights converted once per test session into a temporary weights directory."""
    import io

    from weights_convert.__main__ import convert_folder

    source = require_shared("weights")
    target = tmp_path_factory.mktemp("weights")
    log = io.StringIO()
    rc = convert_folder(source, target, out=log)
    # a checkpoint of ../shared/weights that no longer converts is a defect, not a reason to skip
    if rc != 0:
        pytest.fail(f"converting {source} failed (exit {rc}):\n{log.getvalue()}")
    return target


# the RetinaFace golden fixtures of ../shared/fixtures (retinaface_<name>.npz)
RETINAFACE_FIXTURES = [
    "crowd_1024x624",
    "obama_biden_1000x714",
    "hamilton_f100_640x360",
    "group_odd_357x533",
    "noise_240x320",
    "zipckpt_hamilton_f100_640x360",
]


def retinaface_fixture(name: str):
    """A RetinaFace golden fixture of ../shared/fixtures (``retinaface_<name>.npz``), skipping when absent."""
    import numpy as np

    return np.load(require_shared("fixtures", f"retinaface_{name}.npz"), allow_pickle=False)


def retinaface_model_name(fixture: str) -> str:
    """The converted model a fixture was made with (the zip-checkpoint fixtures use the retrained weights)."""
    return "retinaface_mnet025_retrained_zip" if fixture.startswith("zipckpt") else "retinaface"


@pytest.fixture(scope="module")
def detectors(weights_dir):
    """Both converted RetinaFaces at the upstream's reference settings, one frame per call."""
    from jaxface.detector import DetectorConfig, FaceDetector

    cfg = DetectorConfig.reference()
    return {
        n: FaceDetector(weights_dir, n, cfg, batch_size=1)
        for n in ("retinaface", "retinaface_mnet025_retrained_zip")
    }


def copy_frames(src, dst, n: int) -> str:
    """The first ``n`` files of a frame folder copied into a new folder ``dst`` (a short camera); returns its path."""
    from pathlib import Path

    dst = Path(dst)
    dst.mkdir(parents=True)
    for f in sorted(Path(src).iterdir())[:n]:
        shutil.copyfile(f, dst / f.name)
    return str(dst)


def youtube_clip(person: str):
    """The first clip folder of ``person`` in the shared YouTube Faces sample (skips when absent)."""
    root = require_shared("data", "youtube_faces", person)
    return next(p for p in sorted(root.iterdir()) if p.is_dir())


def job_outputs(out) -> dict:
    """What two runs of a job into ``out`` must agree on: every CSV's bytes and summary.json's identities, groups,
    errors and cameras (the engines' equality tests add the store tables they compare)."""
    import json
    from pathlib import Path

    out = Path(out)
    summary = json.loads((out / "summary.json").read_text())
    return {
        "csv": {p.name: p.read_bytes() for p in sorted(out.glob("*.csv"))},
        **{k: summary.get(k) for k in ("identities", "groups", "errors", "cameras")},
    }


def csv_track_rows(out, camera: str):
    """A run's ``<camera>.csv`` as (``tracking.stitch.TrackRows``, identity per row), for comparing two runs' tracks."""
    import csv
    from pathlib import Path

    import numpy as np

    from tracking.stitch import TrackRows

    frames, ids, boxes, names = [], [], [], []
    with open(Path(out) / f"{camera}.csv", encoding="utf-8") as f:
        for fields in csv.reader(f):
            left, top, w, h = (float(v) for v in fields[2:6])
            frames.append(int(fields[0]))
            ids.append(int(fields[1]))
            boxes.append((left, top, left + w, top + h))
            names.append(fields[10])
    return TrackRows.of(frames, ids, np.asarray(boxes).reshape(-1, 4)), names

"""The stateful shell of the multi-camera job: readers in, compiled steps, writers out, checkpoints for --resume.

Output folder layout (documented in docs/outputs.md; the names are jaxface.rundir's):

* ``<camera>.csv``: MOTChallenge rows ``frame,track_id,left,top,width,height,score,-1,-1,-1,identity,similarity``
  (no header; score -1 where the box is a Kalman prediction on a frame without detection), appended and flushed as the
  job runs;
* ``summary.json``: per identity the cameras, frame counts and time ranges where it appeared, per camera its frames
  and errors, and the run metadata (weights, thresholds, versions, timings), with ``status`` complete / interrupted /
  failed;
* ``<camera>.mp4`` with ``--video``: annotated frames;
* ``.jaxface_checkpoint/checkpoint.jxc``: ONE file (written under a temporary name, fsynced, then renamed over the
  old one) holding the tracker state, identity evidence, the CSV byte offsets and sha256 of the last checkpoint and
  the job's fingerprint (inputs with sizes and mtimes, config, gallery content, weights, version), behind a sha256
  of the whole payload; ``--resume`` verifies all of it before touching anything and continues from it;
* ``.jaxface_reserve``: a few MB held while the job runs and deleted on a write failure, so the final ``failed``
  summary still fits on a full disk.

Sink interface (:class:`Sink`, a ``typing.Protocol``): :func:`run_job` drives any object with these methods, called
in this order (``MemorySink`` keeps rows in memory, ``DirectorySink`` writes the folder above, the track store's
``StoreSink`` wraps one and also has the two methods of :class:`RecordingSink`):

* ``begin(infos, meta, resume) -> (checkpoint_meta, tracker_arrays) | None``: once, before any frame. ``infos`` are
  the opened cameras' :class:`~jaxface.video.SourceInfo`, ``meta`` the run metadata (``meta["fingerprint"]`` says
  what the job is: compare it before resuming). Returns the state to resume from, or None to start at step 0.
  Raises :class:`OutputError` (a subclass for resume problems: :class:`ResumeError`) before writing anything.
* ``write(c, rows, frame=None, scale=1.0)``: the rows of camera ``c`` for one step (only cameras with a frame this
  step); ``frame`` is the decoded BGR frame and ``scale`` maps row boxes onto it (for drawing).
* ``error(camera, message, fatal)``: a problem of one camera (``"*"``: the job); fatal when the camera stopped.
* ``checkpoint(step, state, identities)``: everything up to ``step`` steps is written; make it resumable.
* ``finish(status, report)``: once, last, also after failures: ``status`` is complete / interrupted / failed.
* optional (:class:`RecordingSink`): ``add_recognitions(step, keys, embeddings, detections)`` after every step's
  recognitions (then faces are embedded even without a gallery) and ``add_tentative(step, rows)`` with the boxes of
  the tracks not reported yet; run_job passes them to the pipeline explicitly, in job camera indices.
"""

import errno
import hashlib
import io
import json
import math
import os
import signal
import socket
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import jax
import jax.numpy as jnp
import numpy as np

import jaxface
import tracking
from jaxface._fs import fsync_dir
from jaxface.detector import letterbox
from jaxface.rundir import (
    CHECKPOINT_DIR,
    CHECKPOINT_FILE,
    MANIFEST_FILE,
    MAX_CHECKPOINT_BYTES,
    RESERVE_FILE,
    STORE_FILE,
    SUMMARY_FILE,
    WRITE_TEST_FILE,
    InputGuard,
    JobError,
    OutputError,
    ResumeError,
    RunFolderError,
    SummaryBuilder,
    TrackRow,
    claim_outputs,
    clear_for_force,
    format_row,
    job_names,
    job_paths,
    json_default,
    make_output_folder,
    member,
    open_nofollow,
    read_limited,
    summary_text,
)
from jaxface.video import (
    IMAGE_SUFFIXES,
    CameraReader,
    SourceError,
    camera_names,
    check_camera_names,
    open_source,
)

if TYPE_CHECKING:  # the job loop is driven by the facade and never imports it
    from jaxface.pipeline import FacePipeline, TrackIdentities

CHECKPOINT_MAGIC = b"JAXFACE-CHECKPOINT 2\n"
CHECKPOINT_FORMAT = 2
# checkpoint files of jaxface before format 2 (two files renamed one after the other); recognised, never resumed
_LEGACY_CHECKPOINT_FILES = (
    "checkpoint.json",
    "tracker.npz",
    "checkpoint.tmp.json",
    "tracker.tmp.npz",
)
RESERVE_BYTES = (
    4 * 2**20
)  # room for the final summary on a full disk (summaries of long runs are ~100 kB)
_FIXED_OUTPUTS = (
    SUMMARY_FILE,
    "summary.json.partial",
    f".{SUMMARY_FILE}.tmp",
    RESERVE_FILE,
    WRITE_TEST_FILE,
    STORE_FILE,  # the track store (jaxface.trackstore) and its SQLite journal
    f"{STORE_FILE}-journal",
)


class Sink(Protocol):
    """What :func:`run_job` writes to (the module docstring says when each is called)."""

    def begin(self, infos, meta: dict, resume: bool): ...

    def write(self, c: int, rows: list[TrackRow], frame=None, scale: float = 1.0) -> None: ...

    def error(self, camera: str, message: str, fatal: bool) -> None: ...

    def checkpoint(self, step: int, state, identities) -> None: ...

    def finish(self, status: str, report: dict) -> None: ...


class RecordingSink(Sink, Protocol):
    """A sink that also keeps every recognition and the boxes of tracks not reported yet (the track store)."""

    def add_recognitions(self, step: int, keys, embeddings, detections) -> None: ...

    def add_tentative(self, step: int, rows) -> None: ...


def _open_for_write(path: Path, mode: str):
    """Every byte the DirectorySink writes goes through here: unbuffered, so what ``write`` returned is in the file
    (tests put a simulated full disk behind this function)."""
    return open(path, mode, buffering=0, opener=open_nofollow)  # never through a planted link


def _write_all(f, data: bytes, path) -> None:
    """Write all of ``data`` to a raw file (raw writes may be partial); OSError names the file."""
    view = memoryview(data)
    try:
        while view:
            n = f.write(view)
            if not n:
                raise OSError(errno.EIO, "write returned no progress")
            view = view[n:]
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc


def _atomic_write(path: Path, data: bytes, durable: bool = False) -> None:
    """Replace ``path`` by ``data`` with one rename: readers see the old file or the new one, never a mix. A failed
    write removes its temporary file (a killed process leaves it; the next write overwrites it)."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with _open_for_write(tmp, "wb") as f:
            _write_all(f, data, tmp)
            if durable:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except Exception:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
    if durable:
        fsync_dir(path.parent)


def _tag_nonfinite(obj):
    """Checkpoint JSON keeps NaN/inf exactly (as tagged objects) and stays strict JSON."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return {"__float__": repr(obj)}
    if isinstance(obj, dict):
        return {k: _tag_nonfinite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_tag_nonfinite(v) for v in obj]
    return obj


def _untag_nonfinite(d: dict):
    return float(d["__float__"]) if set(d) == {"__float__"} else d


class MemorySink:
    """Keeps every row in memory (the Python API on arrays)."""

    def __init__(self):
        self.rows: list[list[TrackRow]] = []
        self.errors: list[dict] = []
        self.summary = SummaryBuilder()
        self.infos = []

    def begin(self, infos, meta, resume: bool):
        self.infos = infos
        self.meta = meta  # the run metadata (config, each camera's processing scale...)
        self.rows = [[] for _ in infos]
        return None

    def write(self, c: int, rows: list["TrackRow"], frame=None, scale: float = 1.0):
        self.rows[c].extend(rows)
        for r in rows:
            self.summary.add(self.infos[c].name, self.infos[c].fps, r)

    def error(self, camera: str, message: str, fatal: bool):
        self.errors.append({"camera": camera, "error": message, "fatal": fatal})

    def checkpoint(self, step, state, identities):
        pass

    def finish(self, status: str, report: dict):
        self.report = report


class DirectorySink:
    """Writes the output folder incrementally; see the module docstring for the layout.

    Rows are written and flushed (unbuffered) on every step; a checkpoint fsyncs them and records their offsets.
    A fresh run refuses a non-empty folder unless ``force`` (which deletes only the files this job writes);
    ``begin(..., resume=True)`` verifies the checkpoint, the job's fingerprint and the CSVs before changing anything.
    """

    def __init__(
        self,
        out_dir: str | Path,
        video: bool = False,
        checkpoint_every: int = 100,
        force: bool = False,
    ):
        if (
            isinstance(checkpoint_every, bool)
            or not isinstance(checkpoint_every, int)
            or checkpoint_every < 1
        ):
            raise JobError(f"checkpoint_every must be an integer >= 1, got {checkpoint_every!r}")
        self.out_dir = Path(out_dir)
        self.video = video
        self.checkpoint_every = checkpoint_every
        self.force = force
        self.summary = SummaryBuilder()
        self.errors: list[dict] = []
        self.infos = []
        self.meta: dict = {}
        self._files = []
        self._paths: list[Path] = []
        self._complete: list[int] = []  # per CSV: bytes of complete rows written
        self._hashers = []
        self._writers = []
        self._resumed_step = None
        self._guard = InputGuard()
        make_output_folder(self.out_dir)

    # -- checkpoint files --
    @property
    def ckpt_dir(self) -> Path:
        return self.out_dir / CHECKPOINT_DIR

    @property
    def ckpt_path(self) -> Path:
        return self.ckpt_dir / CHECKPOINT_FILE

    def load_checkpoint(self):
        """(meta, tracker arrays) of the folder's checkpoint, None when there is none; ResumeError when it is
        damaged or of an older format. Reads only."""
        try:
            path = member(self.out_dir, f"{CHECKPOINT_DIR}/{CHECKPOINT_FILE}", "checkpoint")
        except RunFolderError as exc:
            raise ResumeError(f"--resume: {exc}; nothing in {self.out_dir} was changed") from None
        if not path.is_file():
            if any((self.ckpt_dir / n).exists() for n in _LEGACY_CHECKPOINT_FILES):
                raise ResumeError(
                    f"--resume: {self.ckpt_dir} was written by an older jaxface (two-file checkpoint, which cannot "
                    "be verified); start again with --force"
                )
            return None
        try:
            data = read_limited(path, MAX_CHECKPOINT_BYTES, "checkpoint")
        except RunFolderError as exc:
            raise ResumeError(f"--resume: {exc}; nothing in {self.out_dir} was changed") from None
        except OSError as exc:
            raise ResumeError(
                f"--resume: cannot read the checkpoint {path}: {exc.strerror or exc}"
            ) from exc
        what = _checkpoint_problem(data)
        if what is None:
            try:
                with np.load(
                    io.BytesIO(data[len(CHECKPOINT_MAGIC) + 65 :]), allow_pickle=False
                ) as npz:
                    arrays = {k: npz[k] for k in npz.files}
                meta = json.loads(arrays.pop("__meta__").tobytes(), object_hook=_untag_nonfinite)
                if meta.get("format") != CHECKPOINT_FORMAT:
                    what = f"format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT}"
            except (
                ValueError,
                KeyError,
                OSError,
                EOFError,
            ) as exc:  # zip or JSON damage behind a good checksum
                what = f"unreadable contents ({type(exc).__name__}: {exc})"
        if what is not None:
            raise ResumeError(
                f"--resume: damaged checkpoint {path}: {what}; nothing in {self.out_dir} was changed (start again "
                "with --force)"
            )
        return meta, arrays

    def _folder_entries(self) -> list[str]:
        return sorted(
            p.name for p in self.out_dir.iterdir() if p.name not in (WRITE_TEST_FILE, MANIFEST_FILE)
        )

    def _verify_resume(self, infos, fingerprint):
        """The checkpoint to resume from, after checking it against this job and the CSVs (ResumeError if not)."""
        loaded = self.load_checkpoint()
        if loaded is None:
            # empty, or stopped before its first checkpoint (only this job's own files): nothing to verify
            own = {*_FIXED_OUTPUTS, CHECKPOINT_DIR, MANIFEST_FILE} | {
                f"{i.name}.{x}" for i in infos for x in ("csv", "mp4")
            }
            entries = [e for e in self._folder_entries() if e not in own]
            if self.ckpt_dir.is_dir():
                entries += [
                    f"{CHECKPOINT_DIR}/{p.name}"
                    for p in self.ckpt_dir.iterdir()
                    if p.name != f".{CHECKPOINT_FILE}.tmp"
                ]
            if entries:
                raise ResumeError(
                    f"--resume: {self.out_dir} holds no jaxface checkpoint ({CHECKPOINT_DIR}/{CHECKPOINT_FILE}) but "
                    f"is not empty ({_listing(entries)}); start again with --force, or use another folder"
                )
            print(
                f"note: no checkpoint in {self.out_dir}; starting from the beginning",
                file=sys.stderr,
            )
            return None
        ck, arrays = loaded
        names = [i.name for i in infos]
        problems = _differences(ck.get("fingerprint"), json.loads(json.dumps(fingerprint)))
        if ck.get("cameras") != names:
            problems.insert(0, f"cameras: checkpoint {ck.get('cameras')}, now {names}")
        if problems:
            raise ResumeError(
                f"--resume: {self.out_dir} holds another job's results: "
                + "; ".join(problems[:8])
                + (f" (and {len(problems) - 8} more)" if len(problems) > 8 else "")
                + ". Resume with the same inputs and options, or start again with --force"
            )
        for c, name in enumerate(names):
            try:  # a CSV that is a link would be truncated and appended to through it
                path = member(self.out_dir, f"{name}.csv", f"CSV of camera {name!r}")
            except RunFolderError as exc:
                raise ResumeError(
                    f"--resume: {exc}; nothing in {self.out_dir} was changed"
                ) from None
            offset, digest = ck["csv_offsets"][c], ck["csv_sha256"][c]
            try:
                size = path.stat().st_size
                with open(path, "rb") as f:
                    prefix = f.read(offset)
            except OSError as exc:
                raise ResumeError(
                    f"--resume: {path}: {exc.strerror or exc}; it was written up to byte {offset}"
                ) from exc
            if size < offset or hashlib.sha256(prefix).hexdigest() != digest:
                raise ResumeError(
                    f"--resume: {path} is not the file the checkpoint recorded (size {size}, checkpoint {offset} bytes "
                    "with another sha256): it was changed since; start again with --force"
                )
        return ck, arrays

    def _clear_previous_outputs(self, infos) -> None:
        """--force: delete the files that the folder's manifest proves a jaxface run wrote (rundir.clear_for_force),
        never an input and nothing else; refused (OutputError) when another file sits where this job writes."""
        removed = clear_for_force(self.out_dir, self._guard, self._planned_names(infos))
        kept = self._folder_entries()
        print(
            f"note: --force: removed {len(removed)} file(s) of an earlier run from {self.out_dir}"
            + (f"; kept {len(kept)} other(s): {_listing(kept)}" if kept else ""),
            file=sys.stderr,
        )

    def begin(self, infos, meta, resume: bool):
        self.infos = infos
        self.meta = meta
        self.started = time.time()
        fingerprint = meta.get("fingerprint")
        restored = None
        # everything that can refuse the folder happens before the first byte is written
        self._guard = InputGuard(i.path for i in infos)
        problem = self._guard.problem(self._planned_outputs(infos))
        if problem is not None:
            raise OutputError(problem)
        if resume:
            restored = self._verify_resume(infos, fingerprint)
        elif self._folder_entries():
            if not self.force:
                raise OutputError(
                    f"output folder {self.out_dir} is not empty ({_listing(self._folder_entries())}): continue its run "
                    "with --resume, replace its jaxface outputs with --force, or choose another folder"
                )
            self._clear_previous_outputs(infos)
        self._make_reserve()
        claim_outputs(
            self.out_dir, self._planned_names(infos)
        )  # --force can prove these are the job's
        self._files, self._paths, self._complete, self._hashers = [], [], [], []
        for c, info in enumerate(infos):
            path = self.out_dir / f"{info.name}.csv"
            hasher = hashlib.sha256()
            if restored is not None:
                offset = restored[0]["csv_offsets"][c]
                # rows written after the last checkpoint are dropped: they are computed again
                os.truncate(path, offset)
                with open(path, "rb") as f:
                    hasher.update(f.read())
                self._files.append(_open_for_write(path, "ab"))
                self._complete.append(offset)
            else:
                self._files.append(_open_for_write(path, "wb"))
                self._complete.append(0)
            self._paths.append(path)
            self._hashers.append(hasher)
        if restored is not None:
            ck = restored[0]
            self.summary.restore(ck["summary"])
            self.errors = ck.get("errors", [])
            self._resumed_step = int(ck["step"])
        self._writers = [None] * len(infos)
        self._write_summary("running")
        return restored

    def _planned_names(self, infos) -> list[str]:
        """Every name this job (and its batch pass) writes in the folder: files, and the folders it writes into."""
        return job_names([i.name for i in infos], self.video)

    def _planned_outputs(self, infos) -> list[Path]:
        """Every path this job may write or replace in the folder (one stands for each folder it writes in)."""
        return job_paths(self.out_dir, self._planned_names(infos)) + [self.ckpt_path]

    def _make_reserve(self) -> None:
        path = self.out_dir / RESERVE_FILE
        try:
            with _open_for_write(path, "wb") as f:
                _write_all(
                    f, os.urandom(RESERVE_BYTES), path
                )  # random: no file system compresses it away
        except OSError as exc:
            try:
                path.unlink()
            except OSError:
                pass
            raise OutputError(
                f"cannot write to output folder {self.out_dir}: {exc.strerror or exc} (while reserving "
                f"{RESERVE_BYTES // 2**20} MB for the final summary)"
            ) from exc

    def _drop_reserve(self) -> None:
        try:
            (self.out_dir / RESERVE_FILE).unlink()
        except OSError:
            pass

    def _video_writer(self, c: int, frame, fps: float):
        import cv2

        suffix = "" if not self._resumed_step else f".from{self._resumed_step}"
        path = self.out_dir / f"{self.infos[c].name}{suffix}.mp4"
        problem = self._guard.problem([path])
        if problem is not None:
            raise OutputError(problem)
        writer = cv2.VideoWriter(
            str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (frame.shape[1], frame.shape[0])
        )
        if not writer.isOpened():
            raise OutputError(f"cannot open video writer for {path}")
        return writer

    def write(self, c: int, rows: list["TrackRow"], frame=None, scale: float = 1.0):
        if rows:
            data = "".join(format_row(r) for r in rows).encode("utf-8")
            _write_all(self._files[c], data, self._paths[c])
            self._complete[c] += len(data)
            self._hashers[c].update(data)
            for r in rows:
                self.summary.add(self.infos[c].name, self.infos[c].fps, r)
        if self.video and frame is not None:
            if self._writers[c] is None:
                self._writers[c] = self._video_writer(c, frame, self.infos[c].fps)
            self._writers[c].write(annotate(frame, rows, scale))

    def error(self, camera: str, message: str, fatal: bool):
        entry = {"camera": camera, "error": message, "fatal": fatal}
        if entry not in self.errors:  # a resumed run reports its unopenable cameras again
            self.errors.append(entry)

    def checkpoint(self, step: int, state, identities: "TrackIdentities"):
        for f, path in zip(self._files, self._paths):
            try:
                os.fsync(f.fileno())
            except OSError as exc:
                raise OSError(exc.errno, exc.strerror, str(path)) from exc
        arrays = {k: np.asarray(v) for k, v in state._asdict().items()}
        meta = {
            "format": CHECKPOINT_FORMAT,
            "step": step,
            "cameras": [i.name for i in self.infos],
            "fingerprint": self.meta.get("fingerprint"),
            "csv_offsets": list(self._complete),
            "csv_sha256": [h.hexdigest() for h in self._hashers],
            "identities": identities.to_json(),
            "summary": self.summary.state(),
            "errors": self.errors,
        }
        text = json.dumps(_tag_nonfinite(meta), allow_nan=False, default=json_default)
        buf = io.BytesIO()
        np.savez(buf, __meta__=np.frombuffer(text.encode("utf-8"), np.uint8), **arrays)
        payload = buf.getvalue()
        digest = hashlib.sha256(payload).hexdigest().encode("ascii")
        self.ckpt_dir.mkdir(exist_ok=True)
        _atomic_write(self.ckpt_path, CHECKPOINT_MAGIC + digest + b"\n" + payload, durable=True)
        self._write_summary("running")

    def _write_summary(self, status: str, report: dict | None = None):
        payload = {
            "status": status,
            "cameras": {
                i.name: {
                    "path": i.path,
                    "kind": i.kind,
                    "fps": i.fps,
                    "frames_expected": i.num_frames,
                    "size": [i.width, i.height],
                    "csv": f"{i.name}.csv",
                    **({"note": i.note} if getattr(i, "note", None) else {}),
                }
                for i in self.infos
            },
            "identities": self.summary.to_json({i.name: i.fps for i in self.infos}),
            "errors": self.errors,
            "run": {**self.meta, **(report or {})},
        }
        _atomic_write(self.out_dir / SUMMARY_FILE, summary_text(payload).encode("utf-8"))

    def finish(self, status: str, report: dict):
        # first give the reserve back: on a full disk it is what lets the final summary be written
        self._drop_reserve()
        for f, path in zip(self._files, self._paths):
            try:
                f.close()
            except OSError as exc:
                self.errors.append(
                    {"camera": "*", "error": f"closing {path}: {exc}", "fatal": True}
                )
        if status != "complete":
            # a write that failed half way leaves part of a row: cut each CSV back to its last complete row
            for path, size in zip(self._paths, self._complete):
                try:
                    if path.stat().st_size > size:
                        os.truncate(path, size)
                except OSError as exc:
                    self.errors.append(
                        {
                            "camera": "*",
                            "error": f"cutting {path} back to its last row: {exc}",
                            "fatal": True,
                        }
                    )
        for w in self._writers:
            if w is not None:
                w.release()
        for tmp in (
            self.ckpt_dir / f".{CHECKPOINT_FILE}.tmp",
            self.out_dir / "summary.json.partial",
        ):
            try:
                tmp.unlink()
            except OSError:
                pass
        self._write_summary(status, report)


def _checkpoint_problem(data: bytes) -> str | None:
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


def _listing(names: list[str], limit: int = 5) -> str:
    return ", ".join(names[:limit]) + (
        f" and {len(names) - limit} more" if len(names) > limit else ""
    )


def _differences(old, new, prefix: str = "") -> list[str]:
    """Human-readable differences between two JSON values (checkpoint fingerprint against this job's)."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for key in sorted(set(old) | set(new), key=str):
            out += _differences(
                old.get(key), new.get(key), f"{prefix}.{key}" if prefix else str(key)
            )
        return out
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        out = []
        for k, (a, b) in enumerate(zip(old, new)):
            out += _differences(a, b, f"{prefix}[{k}]")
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


def pipeline_metadata(pipe: "FacePipeline") -> dict:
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


def job_fingerprint(pipe: "FacePipeline", inputs: list, names: list[str], fps) -> dict:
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


class _InterruptGuard:
    """SIGINT during the job, handled so that it never lands inside XLA or a decoder: the first sets a flag that the
    loop checks between steps (the job then stops cleanly, status interrupted); a second aborts the process at once
    (exit 130, even when the main thread is busy inside a compiled call: a watcher thread sees the signal through
    ``signal.set_wakeup_fd``). Outside the main thread (where handlers cannot be set) it does nothing."""

    def __init__(self):
        self.flag = threading.Event()
        self._active = False

    def __enter__(self):
        if self._active or threading.current_thread() is not threading.main_thread():
            return self
        try:
            self._old_handler = signal.signal(signal.SIGINT, self._on_signal)
        except (ValueError, OSError):
            return self
        self._active = True
        self._rsock, self._wsock = socket.socketpair()
        self._wsock.setblocking(False)
        try:
            self._old_fd = signal.set_wakeup_fd(self._wsock.fileno(), warn_on_full_buffer=False)
        except (ValueError, OSError):
            self._old_fd = None
        self._watcher = threading.Thread(target=self._watch, daemon=True, name="jaxface-sigint")
        self._watcher.start()
        return self

    def _on_signal(self, signum, frame):
        if not self.flag.is_set():
            self.flag.set()
            print(
                "\ninterrupt: stopping after this step (press Ctrl-C again to abort at once)",
                file=sys.stderr,
                flush=True,
            )

    def _watch(self):
        seen = 0
        while True:
            try:
                data = self._rsock.recv(64)
            except OSError:
                return
            if not data:
                return
            seen += data.count(bytes([signal.SIGINT]))
            if seen >= 1:
                self.flag.set()
            if seen >= 2:
                os.write(
                    2,
                    b"\naborted by a second interrupt; continue with --resume from the last checkpoint\n",
                )
                os._exit(130)

    def is_set(self) -> bool:
        return self.flag.is_set()

    def __exit__(self, *exc):
        if not self._active:
            return False
        self._active = False
        if self._old_fd is not None:
            signal.set_wakeup_fd(self._old_fd)
        signal.signal(signal.SIGINT, self._old_handler)
        self._wsock.close()
        self._watcher.join(timeout=5.0)
        self._rsock.close()
        return False


def annotate(frame, rows: list["TrackRow"], scale: float = 1.0):
    import cv2

    out = frame.copy()
    for r in rows:
        x1, y1, x2, y2 = (int(round(v * scale)) for v in r.box_xyxy)
        colour = (0, 200, 0) if r.identity != "unknown" else (0, 165, 255)
        cv2.rectangle(out, (x1, y1), (x2, y2), colour, 2)
        label = f"#{r.track_id} {r.identity} {r.similarity:.2f}"
        cv2.putText(
            out, label, (x1, max(12, y1 - 5)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA
        )
    return out


class Progress:
    def __init__(self, total: int | None, enabled: bool):
        self.total = total
        self.enabled = enabled
        self.start = time.perf_counter()
        self.last = 0.0

    def update(self, done: int, camera_frames: int, force: bool = False):
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self.last < 0.5:
            return
        self.last = now
        elapsed = max(now - self.start, 1e-9)
        fps = camera_frames / elapsed
        text = (
            f"\rframes {done}"
            + (f"/{self.total}" if self.total else "")
            + f"  {fps:.1f} camera-frames/s"
        )
        if self.total and done:
            eta = (self.total - done) * elapsed / done
            text += f"  ETA {int(eta // 60)}:{int(eta % 60):02d}"
        sys.stderr.write(text + "   ")
        sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")


# ---- each camera at its own size, and its processing scale ----------------------------------------------------------
# Canvas buckets: every processed frame size is rounded up to a multiple of 8 (RetinaFace's finest stride, so the
# stride-8..32 maps are no larger than the frame's own), and cameras with the same bucket run as one batch of one
# compiled step. Detection is border-exact (docs/speed.md), so a camera's rows do not depend on the bucket's padding
# or on its companions; a camera alone gets the same bucket, hence the same program.
CANVAS_MULTIPLE = 8
# The automatic scale (PipelineConfig.scale None; docs/speed.md "Each camera at its own size and scale"): the median
# height of the faces RetinaFace finds (score >= min_face_score) in a camera's first AUTO_SCALE_PROBE_FRAMES frames at
# scale 1 decides it. Faces of at least AUTO_SCALE_FACE_PX keep scale 1 (large faces are never shrunk); smaller ones
# are enlarged by the smallest step of AUTO_SCALE_STEPS that brings them there (the largest step when none does), as
# long as the processed frame stays within AUTO_SCALE_MAX_PIXELS. 32 px: the larger anchor of RetinaFace's finest
# level (anchors 16 and 32 px at stride 8), where a face spans 4 stride-8 cells and its eyes are ~13 px apart for the
# 112 x 112 alignment; below it the smallest anchor and 1-2 cells per face are all the detector has. Not tuned on the
# identity evaluation. A camera where no face is found at scale 1 is probed once more at scale 2 (if that fits).
AUTO_SCALE_FACE_PX = 32.0
AUTO_SCALE_STEPS = (1.0, 1.5, 2.0, 3.0, 4.0)
AUTO_SCALE_PROBE_FRAMES = 8
AUTO_SCALE_MAX_PIXELS = 1920 * 1080


def processed_hw(height: int, width: int, scale: float) -> tuple[int, int]:
    """The size a camera's frames are processed at (``scale`` x input size, at least 1 x 1)."""
    return max(1, round(height * scale)), max(1, round(width * scale))


def resize_frame(frame: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """A camera frame at its processed size: INTER_AREA when shrinking (averages, no aliasing), INTER_LINEAR when
    enlarging, as OpenCV's documentation advises (its INTER_AREA enlarges like INTER_NEAREST: blocks of pixels,
    which cost the identity evaluation 75 wrong names at 3x; docs/speed.md)."""
    import cv2

    if frame.shape[:2] == tuple(hw):
        return frame
    shrink = hw[0] * hw[1] < frame.shape[0] * frame.shape[1]
    interpolation = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    return cv2.resize(frame, (hw[1], hw[0]), interpolation=interpolation)


def canvas_bucket(hw: tuple[int, int], multiple: int = CANVAS_MULTIPLE) -> tuple[int, int]:
    """The canvas of a processed frame size: each side rounded up to a multiple of ``multiple``."""
    return tuple(-(-int(v) // multiple) * multiple for v in hw)


def camera_groups(proc_hw: list[tuple[int, int]]) -> list[tuple[tuple[int, int], list[int]]]:
    """Cameras grouped by canvas bucket: [(canvas_hw, [camera indices in order])], in order of first camera."""
    groups: dict[tuple[int, int], list[int]] = {}
    for c, hw in enumerate(proc_hw):
        groups.setdefault(canvas_bucket(hw), []).append(c)
    return list(groups.items())


def choose_scale(face_heights, frame_hw: tuple[int, int]) -> tuple[float, str]:
    """The automatic processing scale of a camera (the rule above) from the face heights found at scale 1, with
    the reason in words."""
    heights = np.asarray(face_heights, np.float64).reshape(-1)
    heights = heights[np.isfinite(heights) & (heights > 0)]
    if heights.size == 0:
        return 1.0, "no face found in the probe frames: scale 1"
    median = float(np.median(heights))
    if median >= AUTO_SCALE_FACE_PX:
        return 1.0, f"median face {median:.1f} px >= {AUTO_SCALE_FACE_PX:g} px: scale 1"
    fits = [s for s in AUTO_SCALE_STEPS if median * s >= AUTO_SCALE_FACE_PX]
    scale = fits[0] if fits else AUTO_SCALE_STEPS[-1]
    why = f"median face {median:.1f} px < {AUTO_SCALE_FACE_PX:g} px"
    h, w = frame_hw
    while scale > 1.0 and h * w * scale * scale > AUTO_SCALE_MAX_PIXELS:
        scale = max(s for s in AUTO_SCALE_STEPS if s < scale)
        why += f" (capped at {AUTO_SCALE_MAX_PIXELS} processed pixels)"
    return scale, f"{why}: scale {scale:g}"


def probe_face_heights(pipe: "FacePipeline", sources, scale: float = 1.0) -> list[np.ndarray]:
    """Per source, the heights (input pixels) of the faces the job's own compiled step finds on its first
    AUTO_SCALE_PROBE_FRAMES frames at ``scale``. ``sources`` of one canvas bucket run as one batch with a throwaway
    tracker state, so cameras that keep this scale reuse the program. Unreadable frames are left out (the job reports
    them); a camera whose frames cannot be read at all gives no heights."""
    hws = [processed_hw(s.info.height, s.info.width, scale) for s in sources]
    canvas_hw = (max(canvas_bucket(hw)[0] for hw in hws), max(canvas_bucket(hw)[1] for hw in hws))
    mean = pipe.detector.model_config.mean_bgr
    heights: list[list[float]] = [[] for _ in sources]
    streams = []
    for s in sources:
        try:
            streams.append(iter(s.frames(0, AUTO_SCALE_PROBE_FRAMES)))
        except Exception:
            streams.append(iter(()))
    for _ in range(AUTO_SCALE_PROBE_FRAMES):
        frames, valid = [], np.zeros(len(sources), bool)
        for k, (s, it, hw) in enumerate(zip(sources, streams, hws)):
            try:
                _index, frame, _error = next(it, (None, None, None))
            except Exception:  # a decoder that fails here fails again in the job, which reports it
                frame, streams[k] = None, iter(())
            if frame is not None and frame.shape == (s.info.height, s.info.width, 3):
                if hw != frame.shape[:2]:
                    frame = resize_frame(frame, hw)
                valid[k] = True
            else:
                frame = np.zeros((1, 1, 3), np.uint8)
            frames.append(frame)
        if not valid.any():
            break
        canvas, sizes = letterbox(frames, canvas_hw, mean)
        _, out = pipe._detect_track(
            jnp.asarray(canvas),
            jnp.asarray(sizes),
            jnp.asarray(valid),
            pipe.init_state(len(sources)),
        )
        det = jax.device_get(out.detections)
        for k, (s, hw) in enumerate(zip(sources, hws)):
            keep = det.valid[k] & valid[k]
            h = (det.boxes[k, keep, 3] - det.boxes[k, keep, 1]) * (s.info.height / hw[0])
            heights[k].extend(float(v) for v in h)
    return [np.asarray(h, np.float64) for h in heights]


def camera_scales(pipe: "FacePipeline", sources) -> tuple[list[float], dict]:
    """Each camera's processing scale (the config's when it is a number, else :func:`choose_scale` on a probe at
    scale 1, cameras of one canvas bucket probed together) and what was decided, per camera name, for summary.json."""
    fixed = pipe.config.scale
    t0 = time.perf_counter()
    if fixed is not None:
        notes = {s.info.name: {"scale": float(fixed), "rule": "fixed (--scale)"} for s in sources}
        return [float(fixed)] * len(sources), {"cameras": notes}
    heights: list = [None] * len(sources)
    probed_at = [1.0] * len(sources)
    for _, cams in camera_groups([(s.info.height, s.info.width) for s in sources]):
        for c, h in zip(cams, probe_face_heights(pipe, [sources[c] for c in cams], 1.0)):
            heights[c] = h
    for c, s in enumerate(
        sources
    ):  # nothing found at scale 1: one more look at scale 2, if that fits
        if heights[c].size == 0 and s.info.height * s.info.width * 4 <= AUTO_SCALE_MAX_PIXELS:
            heights[c], probed_at[c] = probe_face_heights(pipe, [s], 2.0)[0], 2.0
    scales, notes = [], {}
    for s, h, at in zip(sources, heights, probed_at):
        scale, why = choose_scale(h, (s.info.height, s.info.width))
        scales.append(scale)
        notes[s.info.name] = {
            "scale": scale,
            "rule": f"auto: {why}",
            "probe_faces": int(h.size),
            "probe_scale": at,
            "median_face_px": round(float(np.median(h)), 2) if h.size else None,
        }
    return scales, {"cameras": notes, "probe_s": round(time.perf_counter() - t0, 3)}


def _slice_state(state, cams: list[int]):
    """The tracker state of cameras ``cams`` (every leaf has the stream axis first)."""
    index = np.asarray(cams)
    return type(state)(*(leaf[index] for leaf in state))


def _merge_states(states, groups, num: int):
    """One job-wide tracker state (cameras in job order) from the groups' states: what checkpoints hold, so a
    checkpoint does not depend on how cameras were grouped."""
    first = states[0]
    leaves = []
    for k in range(len(first)):
        sample = np.asarray(first[k])
        out = np.zeros((num, *sample.shape[1:]), sample.dtype)
        for st, (_, cams) in zip(states, groups):
            out[np.asarray(cams)] = np.asarray(st[k])
        leaves.append(out)
    return type(first)(*leaves)


def _scatter_cameras(value, cams: list[int], num: int):
    """A (group cameras, ...) array or named tuple of them placed at the job's camera indices (zeros elsewhere)."""
    if isinstance(value, tuple):
        return type(value)(*(_scatter_cameras(v, cams, num) for v in value))
    arr = np.asarray(value)
    out = np.zeros((num, *arr.shape[1:]), arr.dtype)
    out[np.asarray(cams)] = arr
    return out


class _GroupIdentities:
    """The job's TrackIdentities seen with a group's camera numbers (group camera k is job camera ``cams[k]``), so
    that evidence, checkpoints and the store keep job cameras."""

    def __init__(self, inner: "TrackIdentities", cams: list[int]):
        self._inner, self._cams = inner, cams

    def add(self, camera, *args, **kwargs):
        return self._inner.add(self._cams[camera], *args, **kwargs)

    def add_appearance(self, camera, *args, **kwargs):
        return self._inner.add_appearance(self._cams[camera], *args, **kwargs)

    def identity(self, camera, *args, **kwargs):
        return self._inner.identity(self._cams[camera], *args, **kwargs)

    def has(self, camera, *args, **kwargs):
        return self._inner.has(self._cams[camera], *args, **kwargs)

    def is_known(self, camera, *args, **kwargs):
        return self._inner.is_known(self._cams[camera], *args, **kwargs)

    def forget_dead(self, camera, *args, **kwargs):
        return self._inner.forget_dead(self._cams[camera], *args, **kwargs)

    def __getattr__(self, name):  # step, tracks, ... of the job's
        return getattr(self._inner, name)


def _group_callbacks(sink, cams: list[int], num: int):
    """The sink's ``add_recognitions`` and ``add_tentative`` (None where it has none) for one camera group's
    recognise/rows_for_step: they get job camera indices and job-wide arrays, as with one batch of all cameras."""
    rec = getattr(sink, "add_recognitions", None)
    tent = getattr(sink, "add_tentative", None)
    if cams == list(range(num)):
        return rec, tent
    group_rec = group_tent = None
    if rec is not None:

        def group_rec(step, keys, emb, dets):
            return rec(
                step, [(cams[c], t, d) for c, t, d in keys], emb, _scatter_cameras(dets, cams, num)
            )

    if tent is not None:

        def group_tent(step, rows):
            full = [[] for _ in range(num)]
            for k, r in enumerate(rows):
                full[cams[k]] = r
            return tent(step, full)

    return group_rec, group_tent


@dataclass
class _Cameras:
    """The job's opened cameras and how each is processed (decided before the sink begins: the fingerprint and
    the run metadata hold them)."""

    sources: list
    open_errors: list  # (name, message) of the inputs that could not be opened
    infos: list
    scales: list[float]
    processing: (
        dict  # run metadata: each camera's scale, its rule, processed size and canvas; the groups
    )
    proc_hw: list  # each camera's processed (height, width)
    groups: list  # (canvas hw, [camera index]) per canvas group (camera_groups)
    scale_back: np.ndarray  # (C, 4) processed -> input pixels, for the rows' boxes


def _open_cameras(pipe, inputs, names, fps, scales) -> _Cameras:
    """Open every input (those that cannot be opened are kept as errors), choose each camera's scale (probed when
    automatic) and group the cameras by canvas."""
    sources, open_errors = [], []
    for item, name in zip(inputs, names):
        try:
            sources.append(open_source(item, name, fps))
        except SourceError as exc:
            open_errors.append((name, str(exc)))
    infos = [s.info for s in sources]
    if scales is None:
        scales, processing = camera_scales(pipe, sources)
    else:
        opened = {s.info.name for s in sources}
        scales = [float(sc) for sc, n in zip(scales, names) if n in opened]
        processing = {
            "cameras": {
                s.info.name: {"scale": sc, "rule": "given"} for s, sc in zip(sources, scales)
            }
        }
    proc_hw = [processed_hw(i.height, i.width, sc) for i, sc in zip(infos, scales)]
    groups = camera_groups(proc_hw)
    for i, hw in zip(infos, proc_hw):
        processing["cameras"][i.name].update(processed_size=[hw[1], hw[0]])
        processing["cameras"][i.name].update(canvas=list(canvas_bucket(hw))[::-1])
    processing["groups"] = [[infos[c].name for c in cams] for _, cams in groups]
    # boxes are computed on resized frames; outputs go back to input pixels
    scale_back = np.array(
        [
            [i.width / w, i.height / h, i.width / w, i.height / h]
            for i, (h, w) in zip(infos, proc_hw)
        ],
        np.float32,
    ).reshape(-1, 4)
    return _Cameras(sources, open_errors, infos, scales, processing, proc_hw, groups, scale_back)


def _job_meta(pipe, inputs, names, fps, cams: _Cameras) -> dict:
    """The run metadata the sink records (versions, models, processing) with the job's fingerprint."""
    fingerprint = job_fingerprint(pipe, inputs, names, fps)
    fingerprint["scales"] = {i.name: sc for i, sc in zip(cams.infos, cams.scales)}
    return {
        "jaxface": jaxface.__version__,
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": jax.local_device_count(),  # the camera axis is split over them (jaxface.camera_sharding)
        **pipeline_metadata(pipe),
        "processing": cams.processing,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "fingerprint": fingerprint,
    }


def _announce(pipe, sink, cams: _Cameras) -> None:
    """What the user should know before the first step: memory, notes, automatic scales, unopenable cameras."""
    _warn_memory(cams.infos)
    for info in cams.infos:
        if getattr(info, "note", None):
            print(f"note: {info.note}", file=sys.stderr)
    for info, sc in zip(cams.infos, cams.scales):
        if sc != 1.0 and pipe.config.scale is None:
            why = cams.processing["cameras"][info.name]["rule"].removeprefix("auto: ")
            print(
                f"note: {info.name}: processed at scale {sc:g} ({why}; --scale fixes it)",
                file=sys.stderr,
            )
    for name, message in cams.open_errors:
        print(f"error: {message}", file=sys.stderr)
        sink.error(name, message, True)


class _Loop:
    """The steps of one job, as named stages: **read** (the next frame of every camera, decoded ahead by the
    readers and letterboxed per canvas group), **step** (the compiled detect + SORT, or the Kalman prediction, of
    every group, dispatched one step ahead so the device works while the host writes), **recognise** (align and
    embed the tracks that need a name, match them, feed the identities), **write** (each camera's rows to the
    sink) and the periodic checkpoint. Tracking never depends on recognition, so dispatching ahead changes no row."""

    def __init__(self, pipe, sink, cams: _Cameras, restored, progress, max_frames):
        self.pipe, self.sink, self.cams, self.max_frames = pipe, sink, cams, max_frames
        self.num = num = len(cams.sources)
        self.mean = pipe.detector.model_config.mean_bgr
        self.start = 0
        state = pipe.init_state(num)
        self.identities = pipe.new_identities()
        if restored is not None:
            ck, arrays = restored
            self.start = int(ck["step"])
            state = tracking.SortState(**{k: jnp.asarray(arrays[k]) for k in state._fields})
            self.identities = pipe.restore_identities(ck["identities"])
        self.initial_state = state
        self.fresh = (
            restored is None
        )  # a fresh run checkpoints its step 0 (--resume after an early stop)
        groups = cams.groups
        # one tracker state per group (job-wide again for checkpoints), identities seen with group camera numbers
        self.states = [_slice_state(state, g_cams) for _, g_cams in groups]
        self.views = [_GroupIdentities(self.identities, g_cams) for _, g_cams in groups]
        # the sink's optional add_recognitions / add_tentative (the track store's), per group in job cameras
        self.callbacks = [_group_callbacks(sink, g_cams, num) for _, g_cams in groups]
        self.committed = list(self.states)  # the states after the last step processed to the end
        self.readers = [
            CameraReader(s, start=self.start, transform=self._resizer(c))
            for c, s in enumerate(cams.sources)
        ]
        self.active = [True] * num
        self.failed_cameras: set[int] = set()
        total = max((i.num_frames or 0) for i in cams.infos) or None
        self.bar = Progress(total, sys.stderr.isatty() if progress is None else progress)
        self.camera_frames = 0
        self.step_index = self.start
        self.first_step_s = None
        self.recognised = 0
        self.t_start = time.perf_counter()

    def _resizer(self, c):
        cams = self.cams
        if cams.proc_hw[c] == (cams.infos[c].height, cams.infos[c].width):
            return None
        hw = cams.proc_hw[c]
        return lambda f: resize_frame(f, hw)

    # ---- read ----
    def read(self):
        """The next step's frames: per group its canvas and sizes, and per camera its frame number, validity and
        frame. Problems are collected with the batch and reported when it is processed, so a checkpoint never
        holds an error of a step it does not contain."""
        num, cams = self.num, self.cams
        frames, numbers, valid, raw = (
            [],
            np.zeros(num, np.int64),
            np.zeros(num, bool),
            [None] * num,
        )
        problems = []
        for c, r in enumerate(self.readers):
            frame = None
            if self.active[c]:
                item = r.next()
                if item is None:
                    self.active[c] = False
                else:
                    index, frame, error = item
                    if frame is not None and frame.shape != (*cams.proc_hw[c], 3):
                        # the readers check sizes already; this guard keeps any odd frame off the canvas
                        error = f"{cams.infos[c].path} frame {index + 1}: shape {frame.shape}, expected {(*cams.proc_hw[c], 3)}; skipped"
                        frame = None
                    if error is not None:
                        problems.append((c, error, frame is None and index < 0))
                    if frame is not None:
                        numbers[c] = index + 1
                        valid[c] = True
            frames.append(frame if frame is not None else np.zeros((1, 1, 3), np.uint8))
            raw[c] = frame
        canvases = [
            letterbox([frames[c] for c in g_cams], hw, self.mean) for hw, g_cams in cams.groups
        ]
        return canvases, numbers, valid, raw, problems

    def report_problems(self, problems) -> None:
        for c, error, fatal in problems:
            print(f"warning: {error}", file=sys.stderr)
            self.sink.error(self.cams.infos[c].name, error, fatal)
            if "decoding stopped" in error or fatal:
                self.failed_cameras.add(c)

    # ---- step ----
    def launch(self, at_step, canvases, valid):
        """Dispatch step ``at_step``'s compiled detect + SORT (or Kalman prediction) for every group with a frame;
        advances ``states``. Returns (group, device frames, tracks, detections) per launched group."""
        pipe, out = self.pipe, []
        for g, ((_, g_cams), (canvas, sizes)) in enumerate(zip(self.cams.groups, canvases)):
            group_valid = valid[g_cams]
            if not group_valid.any():
                continue  # a group whose cameras all ended or all lost this frame costs nothing
            if at_step % pipe.config.detect_every == 0:
                frames_device = pipe.frames_to_device(canvas)
                self.states[g], o = pipe._detect_track(
                    frames_device, jnp.asarray(sizes), jnp.asarray(group_valid), self.states[g]
                )
                out.append((g, frames_device, o.tracks, o.detections))
            else:
                # prediction only: nothing reads the frames (recognise needs a detection step)
                self.states[g], tracks_dev = pipe._predict_track(self.states[g], group_valid)
                out.append((g, None, tracks_dev, None))
        return out

    # ---- recognise and write ----
    def recognise_and_write(self, step, fetched, numbers, valid, raw, detector_ran) -> None:
        """Per launched group: the faces that need recognition embedded and matched, the rows of every camera
        with a frame written to the sink."""
        pipe, cams = self.pipe, self.cams
        self.identities.step = step
        for g, frames_device, tracks, dets in fetched:
            g_cams = cams.groups[g][1]
            group_valid = valid[g_cams]
            on_rec, on_tent = self.callbacks[g]
            self.recognised += pipe.recognise(
                frames_device,
                step,
                tracks,
                dets,
                self.views[g],
                group_valid,
                detector_ran,
                on_recognition=on_rec,
            )
            rows = pipe.rows_for_step(
                tracks,
                dets,
                self.views[g],
                numbers[g_cams],
                group_valid,
                cams.scale_back[g_cams],
                on_tentative=on_tent,
            )
            for k, c in enumerate(g_cams):
                if valid[c]:
                    self.sink.write(c, rows[k], raw[c], 1.0 / float(cams.scale_back[c][0]))

    def run(self, guard) -> tuple[str, bool]:
        """Every step until the cameras end, ``max_frames`` or an interrupt; returns (status, clean stop)."""
        pipe, sink, max_frames = self.pipe, self.sink, self.max_frames
        status, clean_stop = "complete", False
        if self.fresh:
            sink.checkpoint(self.step_index, self.initial_state, self.identities)  # step 0
        ahead = None  # (step, launched) dispatched early
        batch = self.read()
        while any(self.active) and (max_frames is None or self.step_index < max_frames):
            step = self.step_index
            if guard.is_set():
                return "interrupted", True
            canvases, numbers, valid, raw, problems = batch
            self.report_problems(problems)
            if not valid.any():
                if not any(self.active):
                    break
                batch = self.read()
                self.step_index += 1
                continue
            t0 = time.perf_counter()
            detector_ran = step % pipe.config.detect_every == 0
            launched = ahead[1] if ahead is not None and ahead[0] == step else None
            if launched is None:
                launched = self.launch(step, canvases, valid)
            ahead = None
            self.committed = list(self.states)  # (futures of) the states after this step
            batch = self.read()  # decode/assemble the next step while the device works
            next_valid = batch[2]
            if next_valid.any() and (max_frames is None or step + 1 < max_frames):
                ahead = (step + 1, self.launch(step + 1, batch[0], next_valid))
            fetched = [
                (g, frames_device, jax.device_get(t), None if d is None else jax.device_get(d))
                for g, frames_device, t, d in launched
            ]
            pipe.timings["detect_track_s"] += time.perf_counter() - t0
            self.recognise_and_write(step, fetched, numbers, valid, raw, detector_ran)
            self.camera_frames += int(valid.sum())
            if self.first_step_s is None:
                self.first_step_s = time.perf_counter() - self.t_start
            self.step_index += 1
            self.bar.update(self.step_index, self.camera_frames)
            if self.step_index % getattr(sink, "checkpoint_every", 10**12) == 0:
                sink.checkpoint(
                    self.step_index,
                    _merge_states(self.committed, self.cams.groups, self.num),
                    self.identities,
                )
        if guard.is_set():  # came during the last step
            return "interrupted", True
        return status, clean_stop

    def close(self) -> None:
        for r in self.readers:
            r.close()
        self.bar.close()

    def report(self, status: str, elapsed: float, state) -> dict:
        """run_job's report (and the summary's run fields)."""
        steady = elapsed - (self.first_step_s or 0.0)
        num, frames = self.num, self.camera_frames
        return {
            "status": status,
            "steps": self.step_index,
            "camera_frames": frames,
            "faces_embedded": self.recognised,
            "elapsed_s": round(elapsed, 3),
            "first_step_s": round(self.first_step_s or 0.0, 3),
            "camera_frames_per_s": round(frames / elapsed, 2) if elapsed > 0 else None,
            "steady_camera_frames_per_s": round((frames - num) / steady, 2)
            if steady > 0 and frames > num
            else None,
            "timings_s": {k: round(v, 3) for k, v in self.pipe.timings.items()},
            "errors": len(getattr(self.sink, "errors", [])),
            "failed_cameras": sorted(self.cams.infos[c].name for c in self.failed_cameras)
            + [n for n, _ in self.cams.open_errors],
            "tracker_dropped_detections": int(np.asarray(state.dropped_detections).sum()),
            "ended": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }


def run_job(
    pipe: "FacePipeline",
    inputs: list,
    sink: Sink,
    names: list[str] | None = None,
    fps: float | None = None,
    progress: bool | None = None,
    resume: bool = False,
    max_frames: int | None = None,
    scales: list[float] | None = None,
) -> dict:
    """Process all cameras together, one frame of each per step. Returns a report dict (frames, errors, timings).

    Each camera runs at its own processed size (``scales``, one per input, else the config's scale, else chosen
    per camera by :func:`camera_scales`); cameras of one canvas bucket share one compiled step, and every step
    advances every camera by one frame. A camera's rows are those it gets alone (``tests/test_camera_groups.py``).
    Time segments of one camera should decide the scale once (``camera_scales``) and pass it here.

    Cameras that cannot be opened are reported and left out; the others run. A camera that fails mid-way or a bad
    frame is reported and the remaining cameras continue.

    Raises JobError (a ValueError) before anything is opened when an input is given twice, ``names`` are not
    unique file-system-safe names (see ``jaxface.video.check_camera_names``), ``fps`` is not a positive finite
    number or ``max_frames`` is not an integer >= 1; and what ``sink.begin`` raises (OutputError, ResumeError).
    SIGINT while it runs stops it after the current step with status ``interrupted`` (main thread only).
    """
    _check_job_arguments(inputs, names, fps, max_frames)
    if scales is not None and (
        len(scales) != len(inputs)
        or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.05 <= v <= 4.0
            for v in scales
        )
    ):
        raise JobError(f"scales: expected one factor in [0.05, 4] per input, got {scales!r}")
    names = names or camera_names(
        [str(i) if isinstance(i, (str, Path)) else f"camera{k}" for k, i in enumerate(inputs)]
    )
    cams = _open_cameras(pipe, inputs, names, fps, scales)
    meta = _job_meta(pipe, inputs, names, fps, cams)
    guard = _InterruptGuard().__enter__()  # from here on, Ctrl-C only sets the flag
    try:
        restored = sink.begin(cams.infos, meta, resume)  # meta: each camera's processing size
    except BaseException:
        guard.__exit__(None, None, None)
        raise
    _announce(pipe, sink, cams)
    if not cams.sources:
        try:
            sink.finish("failed", {"frames": 0})
        finally:
            guard.__exit__(None, None, None)
        return {"steps": 0, "camera_frames": 0, "errors": len(cams.open_errors), "status": "failed"}
    try:  # until the loop below owns the guard
        loop = _Loop(pipe, sink, cams, restored, progress, max_frames)
    except BaseException:
        guard.__exit__(None, None, None)
        raise
    status, clean_stop = "complete", False
    # the SIGINT handler stays until the summary is written, and goes whatever happens
    with guard:
        try:
            status, clean_stop = loop.run(guard)
        except KeyboardInterrupt:  # outside the main thread, or raised by a callee: may be mid-step
            status = "interrupted"
        except OSError as exc:
            status = "failed"
            message = f"writing outputs failed: {exc}"
            print(f"error: {message}", file=sys.stderr)
            sink.error("*", message, True)
        except (
            Exception
        ) as exc:  # keep what was written and say what happened, then let the caller see it
            status = "failed"
            message = f"processing failed at step {loop.step_index}: {type(exc).__name__}: {exc}"
            print(f"error: {message}", file=sys.stderr)
            sink.error("*", message, True)
        finally:
            loop.close()
        elapsed = time.perf_counter() - loop.t_start
        # a clean stop is resumable from exactly here; an exception mid-step may leave that step half written, and
        # --resume restarts from the last periodic checkpoint instead
        state = _merge_states(loop.committed, cams.groups, loop.num)
        if status == "complete" or clean_stop:
            try:
                sink.checkpoint(loop.step_index, state, loop.identities)
            except OSError as exc:
                status = "failed"
                message = f"writing the checkpoint failed: {exc}"
                print(f"error: {message}", file=sys.stderr)
                sink.error("*", message, True)
        if (
            status == "complete" and guard.is_set()
        ):  # during the final checkpoint: still an interrupt
            status = "interrupted"
        report = loop.report(status, elapsed, state)
        try:
            sink.finish(status, report)
        except OSError as exc:
            print(f"error: could not write the summary: {exc}", file=sys.stderr)
            report["status"] = "failed"
        if status == "interrupted":
            print(f"interrupted after {loop.step_index} steps", file=sys.stderr)
        return report


# frames one camera holds at once: the reader's queue (CameraReader, 8), the step's batch and the writer's
FRAMES_HELD_PER_CAMERA = 10


def _warn_memory(infos) -> None:
    """Say so before the first step when the cameras' frames alone would take more than half of this machine's
    memory (every camera of a step is decoded, queued and batched at once: docs/scale.md for other ways)."""
    need = sum(FRAMES_HELD_PER_CAMERA * i.height * i.width * 3 for i in infos)
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return
    if need > total / 2:
        print(
            f"warning: {len(infos)} cameras: their frames alone take about {need / 2**30:.1f} GiB, more than half "
            f"of this machine's {total / 2**30:.1f} GiB; run fewer cameras per job, or segments with "
            "--cameras-per-task (docs/scale.md)",
            file=sys.stderr,
        )


def _check_job_arguments(inputs, names, fps, max_frames) -> None:
    if not isinstance(inputs, (list, tuple)) or not inputs:
        raise JobError(f"inputs: expected a non-empty list of cameras, got {inputs!r}")
    if fps is not None and (
        isinstance(fps, bool)
        or not isinstance(fps, (int, float))
        or not (math.isfinite(fps) and 0 < fps <= 1000)
    ):
        raise JobError(f"fps must be a number in (0, 1000], got {fps!r}")
    if max_frames is not None and (
        isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1
    ):
        raise JobError(
            f"max_frames must be an integer >= 1 (or None for all frames), got {max_frames!r}"
        )
    seen: dict[str, int] = {}
    for k, item in enumerate(inputs):
        if isinstance(item, (str, Path)):
            key = os.path.normcase(os.path.realpath(str(item)))
            if key in seen:
                raise JobError(
                    f"input {item} is given twice (inputs {seen[key] + 1} and {k + 1}); each camera must be a "
                    "different file or folder"
                )
            seen[key] = k
    if names is not None:
        try:
            check_camera_names(list(names), len(inputs))
        except ValueError as exc:
            raise JobError(str(exc)) from exc

"""The stateful shell of the multi-camera job: readers in, compiled steps, writers out, checkpoints for --resume.

Output folder layout (documented in docs/outputs.md; the names are jaxface.rundir's):

* ``<camera>.csv``: MOTChallenge rows ``frame,track_id,left,top,width,height,score,-1,-1,-1,identity,similarity``
  (no header; score -1 where the box is a Kalman prediction on a frame without detection), appended and flushed as the
  job runs (in the default mode in bursts: the steps waiting for their batched embeddings, at most
  ``EMBED_HOLD_STEPS``, are written together; every checkpoint writes them first);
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
* optional (the track store's, with ``defers_recognitions`` true): the default mode's batched embeddings
  (:mod:`jaxface.job.embedding_queue`) give a step's recognitions in two halves, ``add_faces(step, keys, detections)``
  at the step and ``add_embeddings(step, embeddings)`` when its batch is embedded, and ``frame(c, frame, rows_frame)``
  at the step for the thumbnails; the step's ``write`` then comes later, without the frame.
"""

import hashlib
import io
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from jaxface._fs import write_all, write_bytes_atomically
from jaxface.job.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_MAGIC,
    LEGACY_CHECKPOINT_FILES,
    checkpoint_problem,
    differences,
    listing,
    tag_nonfinite,
    untag_nonfinite,
)
from jaxface.rundir import (
    CHECKPOINT_DIR,
    CHECKPOINT_FILE,
    JOB_FILES,
    MANIFEST_FILE,
    MAX_CHECKPOINT_BYTES,
    REPORT_FILE,
    RESERVE_FILE,
    SUMMARY_FILE,
    SUMMARY_PARTIAL_FILE,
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

if TYPE_CHECKING:  # the job loop is driven by the facade and never imports it
    from jaxface.job.identities import TrackIdentities


RESERVE_BYTES = (
    4 * 2**20
)  # room for the final summary on a full disk (summaries of long runs are ~100 kB)
# a job's own files at the top of OUTDIR before its batch pass (which adds the report)
_FIXED_OUTPUTS = tuple(n for n in JOB_FILES if n != REPORT_FILE)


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


def _atomic_write(path: Path, data: bytes, durable: bool = False) -> None:
    """Replace ``path`` by ``data`` with one rename (the one atomic writer, under the fixed temporary name the
    manifest lists, through :func:`_open_for_write`); a killed process leaves the temporary file, the next write
    overwrites it."""
    write_bytes_atomically(
        path,
        data,
        durable=durable,
        temp=path.with_name(f".{path.name}.tmp"),
        open_file=lambda tmp: _open_for_write(tmp, "wb"),
    )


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
            if any((self.ckpt_dir / n).exists() for n in LEGACY_CHECKPOINT_FILES):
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
        what = checkpoint_problem(data)
        if what is None:
            try:
                with np.load(
                    io.BytesIO(data[len(CHECKPOINT_MAGIC) + 65 :]), allow_pickle=False
                ) as npz:
                    arrays = {k: npz[k] for k in npz.files}
                meta = json.loads(arrays.pop("__meta__").tobytes(), object_hook=untag_nonfinite)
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
                    f"is not empty ({listing(entries)}); start again with --force, or use another folder"
                )
            print(
                f"note: no checkpoint in {self.out_dir}; starting from the beginning",
                file=sys.stderr,
            )
            return None
        ck, arrays = loaded
        names = [i.name for i in infos]
        problems = differences(ck.get("fingerprint"), json.loads(json.dumps(fingerprint)))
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
            + (f"; kept {len(kept)} other(s): {listing(kept)}" if kept else ""),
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
                    f"output folder {self.out_dir} is not empty ({listing(self._folder_entries())}): continue its run "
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
                write_all(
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
            write_all(self._files[c], data, self._paths[c])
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
        text = json.dumps(tag_nonfinite(meta), allow_nan=False, default=json_default)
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
            self.out_dir / SUMMARY_PARTIAL_FILE,
        ):
            try:
                tmp.unlink()
            except OSError:
                pass
        self._write_summary(status, report)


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

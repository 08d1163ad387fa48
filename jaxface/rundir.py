"""The run folder's contract: the one place that knows the on-disk layout of a run (``OUTDIR``).

Every file and folder name a run writes, the row type and the format and parse of one CSV line, the summary's
serialisation and the errors about the folder live here; the job, the batch pass, the segment merge and the Ray
driver import them instead of spelling them out (docs/architecture.md, docs/outputs.md).

What a job may never write over or delete: its inputs can sit inside its output folder (``jaxface track d/cam.mp4
--out d``), and whatever the options (``--force``, ``--resume``, ``--video``), nothing the job writes or deletes may be one of its inputs: a video file,
a folder of frames or anything inside one. :class:`InputGuard` knows the inputs of one job and answers, for a path
the job is about to write or delete, whether it is one of them (the same file by device and inode, so hard links and
symbolic links to an input count too, or a path inside an input folder).
"""

import csv
import errno
import json
import math
import os
import stat
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import NamedTuple

import numpy as np

from jaxface._fs import file_sha256, write_text_atomically
from jaxface._text import spreadsheet_safe

# ---- names -----------------------------------------------------------------------------------------------------
SUMMARY_FILE = "summary.json"  # who appeared where and when, per camera its frames and errors, the run's metadata
STORE_FILE = (
    "tracks.db"  # the track store (jaxface.trackstore): every recognition, thumbnails, tracks
)
REPORT_FILE = "report.html"  # the page (jaxface.batch.report)
CHECKPOINT_DIR = ".jaxface_checkpoint"  # checkpoint.jxc: what --resume continues
CHECKPOINT_FILE = "checkpoint.jxc"
RESERVE_FILE = ".jaxface_reserve"  # room for the final summary on a full disk, while the job runs
WRITE_TEST_FILE = ".jaxface_write_test"  # the probe that the folder is writable
PENDING_DIR = ".jaxface_batch"  # the batch pass's new files before they replace the job's
BATCH_PLAN = "batch.json"  # in PENDING_DIR: the batch id and the files it replaces
# the job's own CSVs as it wrote them (hard links, no extra space), kept by the batch pass so that --resume of the
# finished run finds the files its checkpoint recorded; FINAL_MANIFEST: the sha256 of the final CSVs
ONLINE_DIR = ".jaxface_online"
FINAL_MANIFEST = "final_sha256.json"
SEGMENTS_DIR = ".jaxface_segments"  # <camera>/<index:05d>/: one segment's own run folder; job.json
DONE_FILE = "DONE.json"
JOB_FILE = "job.json"
RAY_STATE_DIR = (
    ".jaxface_ray"  # workers/<pid>.json: what each Ray worker is doing (removed at the end)
)
CSV_SUFFIX = ".csv"
# every name a job (its batch pass, its segments, Ray) writes at the top of OUTDIR besides each camera's files
SUMMARY_PARTIAL_FILE = (
    f"{SUMMARY_FILE}.partial"  # the summary while a job is being written (removed at the end)
)
JOB_FILES = (
    SUMMARY_FILE,
    SUMMARY_PARTIAL_FILE,
    f".{SUMMARY_FILE}.tmp",
    RESERVE_FILE,
    WRITE_TEST_FILE,
    STORE_FILE,
    f"{STORE_FILE}-journal",
    REPORT_FILE,
)
JOB_FOLDERS = (
    CHECKPOINT_DIR,
    PENDING_DIR,
    ONLINE_DIR,
    f"{ONLINE_DIR}.final",
    SEGMENTS_DIR,
    RAY_STATE_DIR,
)
# what the runs of this folder wrote: {"format": 1, "files": {relative name: sha256 | null}}; null while the run that
# wrote it has not finished (or for a folder); --force deletes only what is listed with the content recorded
MANIFEST_FILE = ".jaxface_manifest.json"
MANIFEST_FORMAT = 1
FOLDER = "folder"  # a folder's entry once its files are recorded (None: a run is writing into it)


def csv_name(camera: str) -> str:
    """A camera's CSV in the run folder."""
    return f"{camera}{CSV_SUFFIX}"


def job_names(cameras, video: bool = False) -> list[str]:
    """Every name a job of ``cameras`` writes in OUTDIR (files, and the folders it writes into): what it claims in
    the manifest and what ``--force`` must be able to clear."""
    names = [*JOB_FILES, *JOB_FOLDERS]
    for camera in cameras:
        names.append(csv_name(camera))
        if video:
            names.append(f"{camera}.mp4")
    return names


def make_output_folder(out_dir: str | Path) -> None:
    """Create OUTDIR if needed and check that a file can be written there; OutputError naming the folder else."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"output folder {out_dir} exists and is a file")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / WRITE_TEST_FILE
        probe.write_text("ok")
        probe.unlink()
    except OSError as exc:
        raise OutputError(
            f"cannot write to output folder {out_dir}: {exc.strerror or exc}"
        ) from exc


def job_paths(out_dir: str | Path, names) -> list[Path]:
    """The paths of ``names`` (:func:`job_names`) in ``out_dir`` and a path inside each job folder: what
    :meth:`InputGuard.problem` checks, so that an input inside one of the job's folders is refused too."""
    out_dir = Path(out_dir)
    return [out_dir / n for n in names] + [out_dir / d / "x" for d in JOB_FOLDERS]


# ---- errors ----------------------------------------------------------------------------------------------------
class OutputError(OSError):
    """The output folder cannot be used or written."""


class ResumeError(OutputError):
    """``--resume`` cannot continue this folder: no or a damaged checkpoint, or another job's (inputs, config...)."""


class JobError(ValueError):
    """The job's arguments are unusable (an input given twice, colliding camera names, a bad fps...)."""


class RunFolderError(ValueError):
    """A file of a run folder is not what jaxface writes there: a path that leaves the folder, a symbolic link, not
    a regular file, larger than a run writes, or not its format. The message names the file and the problem."""


# ---- paths and reads: a run folder is untrusted input -------------------------------------------------------------
# The most a run writes into each file it reads back (a summary of hours of crowds is a few MB; the small records
# are kilobytes): a file larger than that was not written by jaxface, and is refused before it is read.
MAX_SUMMARY_BYTES = 256 * 2**20
MAX_RECORD_BYTES = 16 * 2**20  # batch.json, job.json, DONE.json, final_sha256.json
MAX_CHECKPOINT_BYTES = 4 * 2**30


def member(out_dir: str | Path, name, what: str = "file") -> Path:
    """The path of ``name`` inside the run folder ``out_dir``, for a name read from the folder's own files
    (``summary.json``'s CSV names, ``batch.json``'s plan...) or written by the job. ``name`` must be a relative
    POSIX path of plain components (no absolute path, ``..``, ``.``, empty part, backslash or NUL), and no component
    that exists may be a symbolic link: nothing is followed out of the folder. RunFolderError otherwise."""
    folder = Path(out_dir)
    problem = _name_problem(name, what)
    if problem is not None:
        raise RunFolderError(f"{folder}: {problem}")
    path = folder
    for part in name.split("/"):
        path = path / part
        if path.is_symlink():
            raise RunFolderError(
                f"{path}: the {what} is a symbolic link; jaxface never follows a link out of a run folder "
                "(remove it, or run into a new folder)"
            )
    return path


def _name_problem(name, what: str) -> str | None:
    """Why ``name`` is not a plain relative POSIX name (the syntax :func:`member` accepts), or None."""
    if not isinstance(name, str):
        return f"the {what} should be named by a string, got {type(name).__name__} {_short(name)}"
    if (
        not name
        or "\x00" in name
        or "\\" in name
        or PurePosixPath(name).is_absolute()
        or any(p in ("", ".", "..") for p in name.split("/"))
    ):
        return (
            f"the {what} {name!r} is not a plain name inside the run folder (absolute paths, '..', "
            "empty parts and backslashes are refused)"
        )
    return None


def _short(value, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def read_limited(path: str | Path, limit: int, what: str = "file") -> bytes:
    """The bytes of the regular file ``path``, read without following a link at its last component and without
    blocking on a FIFO; RunFolderError for a link, a FIFO, a device or a file over ``limit`` bytes (checked before
    reading), OSError (FileNotFoundError...) when it cannot be opened."""
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise RunFolderError(
                f"{path}: the {what} is a symbolic link; jaxface never follows a link out of a run folder"
            ) from None
        raise
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise RunFolderError(
                f"{path}: the {what} is not a regular file (a FIFO, device or folder); a run writes plain files"
            )
        if st.st_size > limit:
            raise RunFolderError(
                f"{path}: the {what} is {st.st_size} bytes, more than a jaxface run writes there ({limit})"
            )
        chunks, size = [], 0
        while size <= limit:
            chunk = os.read(fd, min(1 << 20, limit + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        if size > limit:  # grew while being read
            raise RunFolderError(
                f"{path}: the {what} is larger than a jaxface run writes ({limit})"
            )
        return b"".join(chunks)
    finally:
        os.close(fd)


def read_json(path: str | Path, limit: int = MAX_RECORD_BYTES, what: str = "file"):
    """:func:`read_limited`, parsed as JSON; RunFolderError for text that is not JSON or nested too deeply."""
    data = read_limited(path, limit, what)
    try:
        return json.loads(data)
    except RecursionError:
        raise RunFolderError(f"{path}: the {what} is nested too deeply to be jaxface's") from None
    except ValueError as exc:
        raise RunFolderError(f"{path}: the {what} is not JSON ({exc})") from None


def load_summary(out_dir: str | Path) -> dict:
    """``OUTDIR/summary.json`` as a dict (bounded, not through a link); RunFolderError naming the problem, OSError
    (FileNotFoundError...) when it cannot be opened."""
    path = member(out_dir, SUMMARY_FILE, "summary")
    summary = read_json(path, MAX_SUMMARY_BYTES, "summary")
    if not isinstance(summary, dict):
        raise RunFolderError(f"{path}: expected a JSON object, got {type(summary).__name__}")
    return summary


def summary_cameras(summary: dict, out_dir: str | Path) -> dict:
    """The ``cameras`` of a run's summary, checked as the job writes them: an object of camera name -> object whose
    ``csv`` is that camera's own CSV in the folder (``<camera>.csv``, a plain file name, not a link).
    RunFolderError naming the entry otherwise, so that no later step reads or rewrites another file."""
    cameras = summary.get("cameras")
    where = Path(out_dir) / SUMMARY_FILE
    if not isinstance(cameras, dict):
        raise RunFolderError(f"{where}: no 'cameras' object; not a jaxface run folder")
    for name, info in cameras.items():
        if not isinstance(info, dict):
            raise RunFolderError(
                f"{where}: cameras[{name!r}] should be an object, got {type(info).__name__}"
            )
        if "/" in name or name in ("", ".", "..") or info.get("csv") != csv_name(name):
            raise RunFolderError(
                f"{where}: cameras[{name!r}].csv is {_short(info.get('csv'))}; a run writes each camera's rows "
                f"to its own {csv_name('<camera>')} in the folder"
            )
        member(out_dir, info["csv"], f"CSV of camera {name!r}")
    return cameras


def open_nofollow(path: str | Path, flags: int, mode: int = 0o666) -> int:
    """``os.open`` for a file the job writes, refusing a symbolic link at the last component (``opener`` of
    ``open``): a link planted in the run folder is never written through. OutputError for a link."""
    try:
        return os.open(path, flags | getattr(os, "O_NOFOLLOW", 0), mode)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise OutputError(
                f"{path} is a symbolic link; jaxface never writes through a link in its output folder "
                "(remove it, or choose another folder)"
            ) from None
        raise


# ---- rows --------------------------------------------------------------------------------------------------------
@dataclass
class TrackRow:
    """One reported face of one camera on one frame (pixels of the input frames)."""

    frame: int  # 1-based frame number of the camera
    track_id: int  # per camera, 1-based
    box_xyxy: tuple[float, float, float, float]
    score: float  # detection score; -1 on frames where the box is a Kalman prediction only
    identity: str
    similarity: float
    landmarks: np.ndarray | None = None  # (5, 2), when the row came from a detection


CSV_COLUMNS = "frame,track_id,left,top,width,height,score,-1,-1,-1,identity,similarity"


def csv_text(value: str) -> str:
    """A text field that CSV readers parse back and spreadsheets do not run (OWASP "CSV injection"): control
    characters (newlines, tabs...) become spaces, a field starting with ``= + - @`` gets a leading ``'``, and a field
    holding ``,`` or ``"`` is quoted with ``"`` doubled (RFC 4180), so ``csv.reader`` returns the escaped text."""
    text = spreadsheet_safe(
        "".join(" " if ord(ch) < 32 or ord(ch) == 127 else ch for ch in str(value))
    )
    if "," in text or '"' in text:
        text = '"' + text.replace('"', '""') + '"'
    return text


def format_row(r: TrackRow) -> str:
    """One CSV line (MOTChallenge columns, then identity and similarity); the identity is escaped by csv_text."""
    x1, y1, x2, y2 = r.box_xyxy
    name = csv_text(r.identity)
    return (
        f"{r.frame},{r.track_id},{x1:.2f},{y1:.2f},{x2 - x1:.2f},{y2 - y1:.2f},{r.score:.4f},-1,-1,-1,"
        f"{name},{r.similarity:.4f}\n"
    )


CSV_FIELDS = len(CSV_COLUMNS.split(","))  # 12
IDENTITY_FIELD = CSV_COLUMNS.split(",").index(
    "identity"
)  # the identity, then the similarity, end a line


def csv_fields(line: str) -> list[str] | None:
    """The fields of one CSV line as :func:`format_row` writes it (the identity may be quoted, RFC 4180), or None
    when the line has another number of fields (the caller names the file and line)."""
    fields = next(csv.reader([line.rstrip("\n")]), [])
    return fields if len(fields) == CSV_FIELDS else None


def with_track_id(line: str, frame: int, track_id: int) -> str:
    """A CSV line (as :func:`format_row` wrote it) with another frame and track id, the rest unchanged: the merge
    of time segments renumbers tracks without parsing the boxes again."""
    return f"{frame},{track_id},{line.split(',', 2)[2]}"


def with_identity(fields: list[str], identity: str, similarity: float) -> str:
    """The CSV line of ``fields`` (:func:`csv_fields`) with another identity and similarity, as :func:`format_row`
    writes them: the batch pass renames rows without touching their boxes."""
    return ",".join(fields[:IDENTITY_FIELD] + [csv_text(identity), f"{similarity:.4f}"]) + "\n"


# ---- the summary -------------------------------------------------------------------------------------------------
def strict_json(obj):
    """``obj`` with every NaN/inf float replaced by None, so ``json.dumps(allow_nan=False)`` writes strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, np.generic):
        return strict_json(obj.item())
    return obj


def json_default(obj):
    """What JSON cannot hold natively, as the run folder's files write it (NumPy values as numbers and lists)."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


class SummaryRow(NamedTuple):
    """What :meth:`SummaryBuilder.add` reads of a row (a :class:`TrackRow` has it too), for the writers that hold
    only a CSV line's frame, track id and label (the batch pass, the merge of time segments)."""

    frame: int
    track_id: int
    identity: str


class SummaryBuilder:
    """Who appeared where and when, accumulated row by row (constant memory per identity and camera segment)."""

    def __init__(self, gap_s: float = 1.0):
        self.gap_s = gap_s
        self.data: dict = {}
        # (identity, camera) -> the set of its "tracks" list: a lookup per row, not a scan of every track so far
        # (hours of an unenrolled crowd make thousands of tracks per camera); rebuilt from the lists when needed
        self._track_sets: dict = {}

    def add(self, camera: str, fps: float, row: TrackRow | SummaryRow) -> None:
        ident = self.data.setdefault(row.identity, {})
        cam = ident.setdefault(
            camera,
            {
                "frames": 0,
                "first_frame": row.frame,
                "last_frame": row.frame,
                "segments": [],
                "tracks": [],
            },
        )
        # frames counts distinct frames where this identity is on this camera
        if cam.get("_last_counted") != row.frame:
            cam["frames"] += 1
            cam["_last_counted"] = row.frame
        cam["first_frame"] = min(cam["first_frame"], row.frame)
        cam["last_frame"] = max(cam["last_frame"], row.frame)
        t = (row.frame - 1) / fps
        segs = cam["segments"]
        if segs and t - segs[-1][1] <= self.gap_s:
            segs[-1][1] = t
        else:
            segs.append([t, t])
        seen = self._track_sets.get((row.identity, camera))
        if seen is None:
            seen = self._track_sets[(row.identity, camera)] = set(cam["tracks"])
        if row.track_id not in seen:
            seen.add(row.track_id)
            cam["tracks"].append(row.track_id)

    def to_json(self, fps_by_camera: dict[str, float]) -> dict:
        out = {}
        for name, cams in sorted(self.data.items()):
            entry = {"cameras": {}, "total_frames": 0}
            for cam, d in sorted(cams.items()):
                fps = fps_by_camera.get(cam, 25.0)
                entry["cameras"][cam] = {
                    "frames": d["frames"],
                    "first_frame": d["first_frame"],
                    "last_frame": d["last_frame"],
                    "first_time_s": round((d["first_frame"] - 1) / fps, 3),
                    "last_time_s": round((d["last_frame"] - 1) / fps, 3),
                    "time_ranges_s": [
                        [round(a, 3), round(b + 1 / fps, 3)] for a, b in d["segments"]
                    ],
                    "track_ids": sorted(d["tracks"]),
                }
                entry["total_frames"] += d["frames"]
            out[name] = entry
        return out

    def state(self) -> dict:
        return self.data

    def restore(self, data: dict) -> None:
        self.data = data
        self._track_sets = {}


def summary_text(payload: dict) -> str:
    """``summary.json``'s text: strict JSON (no NaN), indented by 2; every writer of a summary goes through here."""
    return json.dumps(strict_json(payload), indent=2, allow_nan=False, default=json_default)


def _identity(path: str | Path) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except (OSError, ValueError):
        return None
    return st.st_dev, st.st_ino


def _real(path: str | Path) -> str:
    return os.path.normcase(os.path.realpath(str(path)))


class InputGuard:
    """The inputs of one job (paths; arrays and other in-memory cameras are nobody's file), for ``protects``."""

    def __init__(self, inputs=()):
        self._files: set[tuple[int, int]] = set()
        self._folders: list[str] = []
        for item in inputs:
            if not isinstance(item, (str, Path)):
                continue
            if os.path.isdir(item):
                self._folders.append(_real(item).rstrip(os.sep) + os.sep)
            ident = _identity(item)
            if ident is not None:
                self._files.add(ident)

    def protects(self, path: str | Path) -> bool:
        """Whether ``path`` is an input, a link to one, or inside an input folder (it need not exist)."""
        ident = _identity(path)
        if ident is not None and ident in self._files:
            return True
        real = _real(path)
        return any((real + os.sep).startswith(folder) for folder in self._folders)

    def problem(self, paths) -> str | None:
        """A message naming the first of ``paths`` (outputs this job is about to write) that is an input, or None."""
        for path in paths:
            if self.protects(path):
                return (
                    f"the output {path} would overwrite an input of this job (a camera's video or frame folder): "
                    "nothing was changed; choose another output folder (--out) or move the input out of it"
                )
        return None

    def holds_input(self, folder: str | Path) -> bool:
        """Whether deleting the tree ``folder`` would delete an input (the folder is, or holds, one)."""
        if self.protects(folder):
            return True
        if not self._files or not os.path.isdir(folder) or os.path.islink(folder):
            return False
        for root, dirs, files in os.walk(folder):
            if any(self.protects(os.path.join(root, n)) for n in (*dirs, *files)):
                return True
        return False


# ---- the manifest: what --force may delete ------------------------------------------------------------------------
def read_manifest(out_dir: str | Path) -> dict[str, str | None]:
    """The manifest's files (name -> sha256 or None); {} when there is none or it is not jaxface's (then nothing in
    the folder is provably a run's)."""
    try:
        data = read_json(member(out_dir, MANIFEST_FILE, "manifest"), MAX_SUMMARY_BYTES, "manifest")
    except (OSError, RunFolderError):
        return {}
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        return {}
    files = data.get("files")
    if not isinstance(files, dict):
        return {}
    return {
        n: d
        for n, d in files.items()
        if (d is None or isinstance(d, str)) and _name_problem(n, "file") is None
    }


def _write_manifest(out_dir: Path, files: dict) -> None:
    text = json.dumps({"format": MANIFEST_FORMAT, "files": dict(sorted(files.items()))}, indent=1)
    write_text_atomically(Path(out_dir) / MANIFEST_FILE, text)


def claim_outputs(out_dir: str | Path, names) -> None:
    """Before a run writes ``names`` (files or folders of OUTDIR), list them in the manifest as being written
    (sha256 None): a run killed half way still leaves a folder whose files --force can prove are jaxface's."""
    files = read_manifest(out_dir)
    names = list(names)
    for n in names:
        files[n] = None
    prefixes = tuple(f"{n}/" for n in names)
    for n in files:  # what is inside a claimed folder is being rewritten too
        if n.startswith(prefixes):
            files[n] = None
    _write_manifest(Path(out_dir), files)


def record_outputs(out_dir: str | Path) -> None:
    """After a run (or relabel, or a merge) finished writing: the sha256 of every listed file as it now is, and of
    every file inside a listed folder. A listed name that does not exist (yet) stays listed as being written;
    a listed file that is now a link is dropped (a link is never proof of anything)."""
    out_dir = Path(out_dir)
    files = read_manifest(out_dir)
    recorded: dict[str, str | None] = {}
    for n in files:
        path = out_dir / n
        if path.is_symlink():
            continue
        recorded.setdefault(n, None)
        if path.is_file():
            recorded[n] = file_digest(path)
        elif path.is_dir():
            recorded[n] = FOLDER  # recorded: from now on only its listed files are the run's
            for root, dirs, names in os.walk(path):
                dirs[:] = [d for d in dirs if not os.path.islink(os.path.join(root, d))]
                for f in names:
                    full = Path(root) / f
                    if not full.is_symlink() and full.is_file():
                        recorded[full.relative_to(out_dir).as_posix()] = file_digest(full)
    _write_manifest(out_dir, recorded)


def file_digest(path: str | Path) -> str:
    """The sha256 of a run-folder file (manifests, DONE records), never read through a link."""
    return file_sha256(path, follow_links=False)


def _tree_names(out_dir: Path, folder: Path):
    """The names (relative to ``out_dir``) of the files inside ``folder`` and of the links to folders there (which
    are removed themselves, never followed)."""
    for root, dirs, names in os.walk(folder):
        for f in [*names, *(d for d in dirs if os.path.islink(os.path.join(root, d)))]:
            yield (Path(root) / f).relative_to(out_dir).as_posix()


def clear_for_force(out_dir: str | Path, guard: "InputGuard", planned) -> list[str]:
    """``--force``: delete what the manifest proves the folder's earlier runs wrote (a listed file whose content is
    the recorded one, or whose run never recorded it; listed folders once empty), never an input, never through a
    link (a link itself is removed only when the manifest lists it). ``planned``: the names the new run writes (files,
    or folders it writes into). Refuses (OutputError, before deleting anything) when a planned name, or anything
    inside a planned folder, would remain: a file jaxface cannot prove it wrote is never overwritten. Returns the
    names removed."""
    out_dir = Path(out_dir)
    files = read_manifest(out_dir)
    victims, changed = [], []
    for n, digest in sorted(files.items()):
        path = out_dir / n
        parent = PurePosixPath(n).parent
        try:  # never through a link: a listed file behind a linked folder is not the run's any more
            if str(parent) != ".":
                member(out_dir, str(parent))
        except RunFolderError:
            continue
        if guard.protects(path) or not (path.is_file() or path.is_symlink()):
            continue
        if path.is_symlink() or digest is None or digest == FOLDER or file_digest(path) == digest:
            victims.append(n)
        else:
            changed.append(n)
    # a folder the last run was still writing into (killed before it recorded its files): what is inside is its
    open_folders = [
        n
        for n, d in files.items()
        if d is None and (out_dir / n).is_dir() and not (out_dir / n).is_symlink()
    ]
    gone = set(victims)
    for n in open_folders:
        try:
            member(out_dir, n)
        except RunFolderError:
            continue
        for rel in _tree_names(out_dir, out_dir / n):
            if rel not in gone and not guard.protects(out_dir / rel):
                victims.append(rel)
                gone.add(rel)
    blocking = []
    for n in planned:
        path = out_dir / n
        if path.is_symlink() or path.is_file():
            if n not in gone:
                blocking.append(n)
        elif path.is_dir():
            blocking += [rel for rel in _tree_names(out_dir, path) if rel not in gone]
    if blocking:
        why = [
            f"{b} (changed since jaxface wrote it)" if b in changed else b for b in sorted(blocking)
        ]
        raise OutputError(
            f"--force: {out_dir} holds files where this job writes that no jaxface run of this folder can be "
            f"shown to have written ({', '.join(why[:5])}{' and more' if len(why) > 5 else ''}); nothing was "
            "deleted: move them away, or choose another output folder"
        )
    for n in victims:
        (out_dir / n).unlink()
    # listed folders (and the folders the removed files were in) that are now empty
    folders = {n for n in files if (out_dir / n).is_dir() and not (out_dir / n).is_symlink()}
    folders |= {str(PurePosixPath(n).parent) for n in victims if "/" in n}
    for d in sorted(folders, key=lambda x: -x.count("/")):
        try:
            (out_dir / d).rmdir()
        except OSError:
            pass  # holds files that are not provably ours: left alone
    if (out_dir / MANIFEST_FILE).is_file():
        (out_dir / MANIFEST_FILE).unlink()
    return victims

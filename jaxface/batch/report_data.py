"""What the report page shows, read from a run folder (:mod:`jaxface.batch.report`): ``summary.json`` parsed into
cards (:class:`Entry`, one per person, group or the ``unknown`` faces) with every malformed part named as a problem,
and from ``tracks.db`` (opened read-only, whatever state it is in) the track counts and each card's thumbnails within
the per-card cap and the page budget."""

from __future__ import annotations

import json
import math
import re
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

from jaxface._sqlite import sqlite_uri
from jaxface.rundir import (
    MAX_SUMMARY_BYTES,
    REPORT_FILE,
    STORE_FILE,
    SUMMARY_FILE,
    RunFolderError,
    read_limited,
)
from jaxface.trackstore import (
    THUMBNAIL_DECLARES,
    thumbnail_header_problem,
)

# the run folder's names (jaxface.rundir), under the names this module has always exported
REPORT_NAME, SUMMARY_NAME, STORE_NAME = REPORT_FILE, SUMMARY_FILE, STORE_FILE

MAX_THUMBS_PER_LABEL = 6
MAX_THUMB_BYTES = 64 * 1024
THUMB_BUDGET_BYTES = 4 * 1024 * 1024

_GROUP_RE = re.compile(r"unknown-([0-9]+)")


class ReportError(Exception):
    """No report at all: no usable summary.json, or the page could not be written."""


# ------------------------------------------------------------------------------------------------
# parsed data


@dataclass
class CameraSpan:
    """Where and when one label was seen on one camera."""

    frames: int
    first_time_s: float | None
    last_time_s: float | None
    ranges: list[tuple[float, float]]
    track_ids: list[int]

    @property
    def seconds(self) -> float:
        return sum(b - a for a, b in merge_ranges(self.ranges, 0.0))


@dataclass
class Entry:
    """One card: a gallery person, a group (``unknown-<k>``) or the plain ``unknown`` faces."""

    label: str
    kind: str  # "person" | "group" | "unknown"
    cameras: dict[str, CameraSpan]
    total_frames: int
    thumbs: list[Thumb] = field(default_factory=list)
    thumbs_available: int = 0
    thumbs_cut_by_budget: bool = False
    # a group's grouping certainty from summary.json (weakest_link, closest_other, cut; None where absent)
    grouping: dict | None = None

    @property
    def seconds(self) -> float:
        return sum(s.seconds for s in self.cameras.values())

    @property
    def num_tracks(self) -> int:
        return sum(len(s.track_ids) for s in self.cameras.values())


@dataclass
class Thumb:
    camera: str
    track_id: int
    rank: int
    frame: int | None
    quality: float | None
    jpeg: bytes = b""


@dataclass
class Store:
    """What the page uses from tracks.db."""

    tracks_per_camera: dict[str, int]
    meta: dict[str, str]
    # (camera, track_id) -> [(rank, quality, frame, size, rowid)], sorted best first
    thumb_index: dict[tuple[str, int], list[tuple[int, float | None, int | None, int, int]]]
    has_thumbnails: bool
    con: sqlite3.Connection | None = None
    # (camera, track_id) -> the track's final label, where the tracks table has one
    track_identity: dict[tuple[str, int], str] = field(default_factory=dict)


@dataclass
class Report:
    """The page and what went wrong making it (each problem names the file and the fault)."""

    html: str
    problems: list[str]
    notes: list[str]


def short_repr(value, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def is_finite(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def merge_ranges(ranges: list[tuple[float, float]], gap: float) -> list[tuple[float, float]]:
    """Sorted ranges with overlaps, and gaps up to ``gap``, joined."""
    out: list[list[float]] = []
    for a, b in sorted(ranges):
        if out and a - out[-1][1] <= gap:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def group_number(label: str) -> int | None:
    m = _GROUP_RE.fullmatch(label)
    return int(m.group(1)) if m else None


# ------------------------------------------------------------------------------------------------
# reading summary.json


def load_summary(path: Path) -> dict:
    """summary.json as a dict; ReportError naming the file and the problem otherwise."""
    try:  # bounded, a regular file, not through a link (a run folder is untrusted input)
        raw = read_limited(path, MAX_SUMMARY_BYTES, "summary")
        text = raw.decode("utf-8")
    except FileNotFoundError:
        raise ReportError(
            f"{path}: not found (expected the summary.json of a jaxface run)"
        ) from None
    except RunFolderError as exc:
        raise ReportError(str(exc)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ReportError(f"{path}: cannot be read: {exc}") from exc
    try:
        data = json.loads(text)
    except RecursionError:
        raise ReportError(f"{path}: nested too deeply to be jaxface's") from None
    except json.JSONDecodeError as exc:
        raise ReportError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ReportError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def _parse_span(where: str, cam: str, raw, problems: list[str]) -> CameraSpan | None:
    if not isinstance(raw, dict):
        problems.append(
            f"{where}.cameras[{cam!r}]: expected an object, got {short_repr(raw)}; left out"
        )
        return None
    frames = raw.get("frames", 0)
    if not is_int(frames) or frames < 0:
        problems.append(
            f"{where}.cameras[{cam!r}].frames: expected a count, got {short_repr(frames)}; shown as 0"
        )
        frames = 0
    ranges: list[tuple[float, float]] = []
    bad = []
    raw_ranges = raw.get("time_ranges_s", [])
    if not isinstance(raw_ranges, list):
        bad.append(raw_ranges)
        raw_ranges = []
    for r in raw_ranges:
        if (
            isinstance(r, list | tuple)
            and len(r) == 2
            and is_finite(r[0])
            and is_finite(r[1])
            and 0 <= r[0] <= r[1]
        ):
            ranges.append((float(r[0]), float(r[1])))
        else:
            bad.append(r)
    if bad:
        problems.append(
            f"{where}.cameras[{cam!r}].time_ranges_s: expected [start, end] pairs of seconds with "
            f"0 <= start <= end, got {len(bad)} other value(s) such as {short_repr(bad[0])}; left out"
        )
    ids_raw = raw.get("track_ids", [])
    track_ids = sorted({t for t in ids_raw if is_int(t)} if isinstance(ids_raw, list) else set())
    if not isinstance(ids_raw, list) or not all(is_int(t) for t in ids_raw):
        problems.append(
            f"{where}.cameras[{cam!r}].track_ids: expected a list of integers, got "
            f"{short_repr(ids_raw)}; only the integers kept"
        )
    first = raw.get("first_time_s")
    last = raw.get("last_time_s")
    return CameraSpan(
        frames=frames,
        first_time_s=float(first) if is_finite(first) else (ranges[0][0] if ranges else None),
        last_time_s=float(last) if is_finite(last) else (ranges[-1][1] if ranges else None),
        ranges=ranges,
        track_ids=track_ids,
    )


def parse_entries(summary: dict, problems: list[str]) -> list[Entry]:
    entries: list[Entry] = []
    seen: set[str] = set()
    for section in ("identities", "groups"):
        block = summary.get(section, {})
        if block is None:
            continue
        if not isinstance(block, dict):
            problems.append(
                f"summary.json: {section}: expected an object of labels, got {short_repr(block)}; "
                "left out"
            )
            continue
        for label, raw in block.items():
            where = f"summary.json: {section}[{label!r}]"
            if label in seen:
                problems.append(f"{where}: the label is also in identities; shown once")
                continue
            if not isinstance(raw, dict):
                problems.append(f"{where}: expected an object, got {short_repr(raw)}; left out")
                continue
            cams_raw = raw.get("cameras", {})
            if not isinstance(cams_raw, dict):
                problems.append(
                    f"{where}.cameras: expected an object, got {short_repr(cams_raw)}; left out"
                )
                cams_raw = {}
            cams = {}
            for cam, span_raw in cams_raw.items():
                span = _parse_span(where, cam, span_raw, problems)
                if span is not None:
                    cams[cam] = span
            total = raw.get("total_frames")
            if not is_int(total) or total < 0:
                total = sum(s.frames for s in cams.values())
            if label == "unknown":
                kind = "unknown"
            elif section == "groups" or group_number(label) is not None:
                kind = "group"
            else:
                kind = "person"
            seen.add(label)
            entries.append(
                Entry(label, kind, cams, total, grouping=_grouping(where, raw, problems))
            )
    return entries


def _grouping(where: str, raw: dict, problems: list[str]) -> dict | None:
    """A group's ``grouping`` entry: its finite numbers (weakest_link, closest_other, cut), or None."""
    block = raw.get("grouping")
    if block is None:
        return None
    if not isinstance(block, dict):
        problems.append(f"{where}.grouping: expected an object, got {short_repr(block)}; left out")
        return None
    out = {}
    for key in ("weakest_link", "closest_other", "cut"):
        value = block.get(key)
        if value is None:
            out[key] = None
        elif is_finite(value) and -1.0 <= value <= 1.0:
            out[key] = float(value)
        else:
            problems.append(
                f"{where}.grouping.{key}: expected a cosine in [-1, 1], got {short_repr(value)}"
            )
            out[key] = None
    return out


def parse_cameras(summary: dict, entries: list[Entry], problems: list[str]) -> dict[str, dict]:
    """Camera name -> its summary entry (an empty dict for cameras only the identities name)."""
    raw = summary.get("cameras", {})
    cams: dict[str, dict] = {}
    if not isinstance(raw, dict):
        problems.append(f"summary.json: cameras: expected an object, got {short_repr(raw)}")
        raw = {}
    for name, info in raw.items():
        if not isinstance(info, dict):
            problems.append(
                f"summary.json: cameras[{name!r}]: expected an object, got {short_repr(info)}"
            )
            info = {}
        cams[name] = info
    for e in entries:
        for cam in e.cameras:
            if cam not in cams:
                problems.append(
                    f"summary.json: {e.label!r} was seen on camera {cam!r}, which cameras does "
                    "not list"
                )
                cams[cam] = {}
    return cams


def camera_seconds(info: dict) -> float | None:
    fps, n = info.get("fps"), info.get("frames_expected")
    if is_finite(fps) and fps > 0 and is_int(n) and n > 0:
        return n / fps
    return None


# ------------------------------------------------------------------------------------------------
# reading tracks.db


def read_store(path: Path, problems: list[str], notes: list[str]) -> Store | None:
    if not path.exists():
        notes.append(
            f"{path.name} is not in the run folder: no face thumbnails; track counts come from "
            f"{SUMMARY_NAME}"
        )
        return None
    what = f"{path.name}: "
    try:
        con = sqlite3.connect(sqlite_uri(path, "ro"), uri=True)
        tables = {
            r[0]
            for r in con.execute("SELECT name FROM sqlite_master WHERE type IN ('table', 'view')")
        }
    except sqlite3.Error as exc:
        problems.append(
            f"{what}cannot be read as a SQLite database ({exc}); no thumbnails, track counts "
            f"from {SUMMARY_NAME}"
        )
        return None
    store = Store({}, {}, {}, False, con)
    try:
        if "meta" in tables:
            store.meta = {str(k): str(v) for k, v in con.execute("SELECT key, value FROM meta")}
        if "tracks" in tables:
            for cam, n in con.execute("SELECT camera, COUNT(*) FROM tracks GROUP BY camera"):
                store.tracks_per_camera[str(cam)] = int(n)
            for cam, tid, ident in con.execute("SELECT camera, track_id, identity FROM tracks"):
                if is_int(tid) and isinstance(ident, str):
                    store.track_identity[(str(cam), tid)] = ident
        else:
            problems.append(f"{what}has no tracks table; track counts from {SUMMARY_NAME}")
        if "thumbnails" in tables:
            store.has_thumbnails = True
            # rowid picks one crop even where ranks repeat (crops the batch pass has not ranked)
            rows = con.execute(
                "SELECT camera, track_id, rank, quality, frame, length(jpeg), rowid FROM thumbnails"
            )
            for cam, tid, rank, quality, frame, size, rowid in rows:
                if not is_int(tid) or not is_int(rank):
                    continue
                store.thumb_index.setdefault((str(cam), tid), []).append(
                    (
                        rank,
                        float(quality) if is_finite(quality) else None,
                        frame if is_int(frame) else None,
                        size if is_int(size) else 0,
                        rowid,
                    )
                )
            for items in store.thumb_index.values():
                items.sort(key=lambda t: (t[0], -(t[1] if t[1] is not None else -math.inf)))
        else:
            problems.append(f"{what}has no thumbnails table; no face thumbnails")
    except sqlite3.Error as exc:
        problems.append(f"{what}reading failed ({exc}); what was read so far is used")
    return store


def thumbnail_problem(data) -> str | None:
    """None when ``data`` is a usable thumbnail: :func:`thumbnail_header_problem` finds nothing, and it then
    decodes; else why not (its message, or ``'not decodable JPEG data'``)."""
    why = thumbnail_header_problem(data)
    if why is not None:
        return why
    import cv2
    import numpy as np

    if cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) is None:
        return "not decodable JPEG data"
    return None


def fill_thumbnails(
    store: Store, entries: list[Entry], problems: list[str], notes: list[str]
) -> None:
    """Picks each card's thumbnails within the per-card cap and the page budget.

    Two passes in page order: first one crop per card, then the rest up to
    ``MAX_THUMBS_PER_LABEL``, so a budget that runs out leaves later cards one face, not none.
    """
    budget = THUMB_BUDGET_BYTES
    too_big: list[str] = []
    not_jpeg: list[str] = []
    huge: list[str] = []  # headers declaring more pixels than a thumbnail has
    pending: dict[int, list] = {}
    for e in entries:
        # every crop of the card's tracks: the best crop of each track first, then by quality; a
        # track the store names differently (an online "unknown" later named) shows its crops on
        # its final card only
        cands = []
        for cam, span in e.cameras.items():
            for tid in span.track_ids:
                if store.track_identity.get((cam, tid), e.label) != e.label:
                    continue
                for rank, quality, frame, size, rowid in store.thumb_index.get((cam, tid), []):
                    q = -(quality if quality is not None else -1e30)
                    cands.append((rank, q, cam, tid, frame, size, rowid))
        cands.sort(key=lambda c: c[:2])
        e.thumbs_available = len(cands)
        pending[id(e)] = cands
    for limit in (1, MAX_THUMBS_PER_LABEL):
        for e in entries:
            cands = pending[id(e)]
            while cands and len(e.thumbs) < limit:
                rank, _, cam, tid, frame, size, rowid = cands[0]
                if size > MAX_THUMB_BYTES:
                    too_big.append(f"{cam} track {tid} rank {rank} ({size} bytes)")
                    cands.pop(0)
                    continue
                if size > budget:
                    e.thumbs_cut_by_budget = True
                    break
                cands.pop(0)
                try:
                    row = store.con.execute(
                        "SELECT jpeg, quality FROM thumbnails WHERE rowid = ?", (rowid,)
                    ).fetchone()
                except sqlite3.Error as exc:
                    problems.append(f"{STORE_NAME}: reading a thumbnail failed ({exc}); left out")
                    return
                data = row[0] if row else None
                why = thumbnail_problem(data)
                if why is not None:
                    where = f"{cam} track {tid} rank {rank}"
                    if why.startswith(THUMBNAIL_DECLARES):
                        huge.append(f"{where}: {why}")
                    else:
                        not_jpeg.append(where)
                    continue
                quality = row[1] if is_finite(row[1]) else None
                e.thumbs.append(Thumb(cam, tid, rank, frame, quality, data))
                budget -= len(data)
    if too_big:
        problems.append(
            f"{STORE_NAME}: {len(too_big)} thumbnail(s) larger than {MAX_THUMB_BYTES} bytes "
            "left out "
            f"(e.g. {too_big[0]})"
        )
    if huge:
        problems.append(
            f"{STORE_NAME}: {len(huge)} thumbnail(s) declare more pixels than a face crop has, left out "
            f"(e.g. {huge[0]})"
        )
    if not_jpeg:
        problems.append(
            f"{STORE_NAME}: {len(not_jpeg)} thumbnail(s) are not decodable JPEG data, left out "
            f"(e.g. {not_jpeg[0]})"
        )
    cut_cards = sum(1 for e in entries if e.thumbs_cut_by_budget)
    if cut_cards:
        notes.append(
            f"the page holds at most {THUMB_BUDGET_BYTES / (1024 * 1024):g} MiB of thumbnails: "
            f"{cut_cards} card(s) show fewer thumbnails than available"
        )


def page_order(entries: list[Entry]) -> list[Entry]:
    """Page order: people by total time (longest first), then groups by number, then unknown."""
    people = sorted((e for e in entries if e.kind == "person"), key=lambda e: (-e.seconds, e.label))
    groups = sorted(
        (e for e in entries if e.kind == "group"),
        key=lambda e: (group_number(e.label) or 0, e.label),
    )
    return people + groups + [e for e in entries if e.kind == "unknown"]

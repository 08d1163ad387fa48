"""The run folder's report page: ``OUTDIR/report.html``, one self-contained file.

``write_report(out_dir)`` reads only ``OUTDIR/summary.json`` (required) and ``OUTDIR/tracks.db``
(optional: without it the page has no face thumbnails and counts tracks from the summary) and
writes ``OUTDIR/report.html`` atomically (a temporary file in the same folder, then a rename).

The page is plain HTML with inline CSS and no JavaScript at all, so it reads the same with
scripting off; a Content-Security-Policy meta tag forbids every fetch except ``data:`` images, so
it never touches the network and a string that slipped through escaping still could not run.
Every string taken from the data (names, camera names, paths, errors, metadata) goes through
:func:`_esc`.

Layout: the run (status, metadata, errors, problems met while reading), a table of cameras
(frames, duration, tracks, people and groups seen, errors), then one card per gallery person, per
group of unenrolled people (``unknown-<k>``) and for the faces left ``unknown``: total time,
cameras, face thumbnails and a timeline with one lane per camera and one bar per time range
(``time_ranges_s``), on one axis for the whole page.

Bounded size, whatever the length of the footage or the number of tracks:

* thumbnails: at most ``MAX_THUMBS_PER_LABEL`` per card (the best crop of each track first, by
  rank then quality, so several tracks and cameras come before a second crop of one track), each
  at most ``MAX_THUMB_BYTES`` of JPEG, and at most ``THUMB_BUDGET_BYTES`` of JPEG on the page:
  every card gets its first crop (in page order) before any card gets a second, and a card cut
  short by the budget says so;
* timelines: ranges closer than 1/``TIMELINE_BINS`` of the axis are drawn as one bar, so a lane
  has at most ``TIMELINE_BINS + 1`` bars (about 65 bytes each);
* track ids: at most ``MAX_TRACK_IDS`` listed per card and camera, then a count.

So the page grows with the number of labels times cameras (lanes), plus at most
``THUMB_BUDGET_BYTES * 4 / 3`` of embedded images.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import math
import os
import re
import sqlite3
import sys
from dataclasses import dataclass, field
from pathlib import Path

from jaxface._fs import write_text_atomically
from jaxface._sqlite import sqlite_uri
from jaxface._text import displayable
from jaxface.images import image_header
from jaxface.rundir import (
    MAX_SUMMARY_BYTES,
    REPORT_FILE,
    STORE_FILE,
    SUMMARY_FILE,
    RunFolderError,
    read_limited,
)

# the run folder's names (jaxface.rundir), under the names this module has always exported
REPORT_NAME, SUMMARY_NAME, STORE_NAME = REPORT_FILE, SUMMARY_FILE, STORE_FILE

MAX_THUMBS_PER_LABEL = 6
MAX_THUMB_BYTES = 64 * 1024
# the most pixels a stored thumbnail's JPEG header may declare before it is decoded: jaxface writes
# jaxface.trackstore.THUMBNAIL_SIZE (112) px square crops; 4 times that on a side is room enough (a 2 KB JPEG can
# declare 23000 x 23000, which decodes into gigabytes)
MAX_THUMB_PIXELS = (4 * 112) ** 2
THUMB_BUDGET_BYTES = 4 * 1024 * 1024
TIMELINE_BINS = 250
MAX_TRACK_IDS = 30
MAX_PROBLEMS_SHOWN = 50

_GROUP_RE = re.compile(r"unknown-([0-9]+)")
_CONTROL_RE = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\x7f\ud800-\udfff]")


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
        return sum(b - a for a, b in _merge(self.ranges, 0.0))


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


# ------------------------------------------------------------------------------------------------
# small helpers


def _esc(value) -> str:
    """Any value as HTML text safe in element content and in quoted attributes, every character that would not be
    seen as itself made visible: lone surrogates (json allows "\\ud800"; they cannot be written as UTF-8) and C0
    controls become U+FFFD as before; tab, newline, carriage return, C1 controls, format characters (U+202E would
    show a path reversed, U+2066 isolates) and line / paragraph separators are shown as escapes (``\\u202e``,
    :func:`jaxface._text.displayable`)."""
    text = value if isinstance(value, str) else str(value)
    text = displayable(_CONTROL_RE.sub("\ufffd", text))
    return html.escape(text, quote=True)


def _short(value, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _finite(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _merge(ranges: list[tuple[float, float]], gap: float) -> list[tuple[float, float]]:
    """Sorted ranges with overlaps, and gaps up to ``gap``, joined."""
    out: list[list[float]] = []
    for a, b in sorted(ranges):
        if out and a - out[-1][1] <= gap:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def _clock(seconds: float, hours: bool) -> str:
    s = int(round(seconds))
    if hours:
        return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"
    return f"{s // 60}:{s % 60:02d}"


def _duration(seconds: float) -> str:
    if seconds < 60:
        return f"{seconds:.1f} s"
    s = int(round(seconds))
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s // 60 % 60:02d} min"


def _tick_step(duration: float) -> float:
    """A round axis step giving at most about 10 ticks."""
    for step in (1, 2, 5, 10, 15, 30, 60, 120, 300, 600, 900, 1800, 3600, 7200, 10800, 21600):
        if duration / step <= 10:
            return float(step)
    return 43200.0 * math.ceil(duration / 43200.0 / 10)


def _group_number(label: str) -> int | None:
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
            f"{where}.cameras[{cam!r}]: expected an object, got {_short(raw)}; left out"
        )
        return None
    frames = raw.get("frames", 0)
    if not _int(frames) or frames < 0:
        problems.append(
            f"{where}.cameras[{cam!r}].frames: expected a count, got {_short(frames)}; shown as 0"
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
            and _finite(r[0])
            and _finite(r[1])
            and 0 <= r[0] <= r[1]
        ):
            ranges.append((float(r[0]), float(r[1])))
        else:
            bad.append(r)
    if bad:
        problems.append(
            f"{where}.cameras[{cam!r}].time_ranges_s: expected [start, end] pairs of seconds with "
            f"0 <= start <= end, got {len(bad)} other value(s) such as {_short(bad[0])}; left out"
        )
    ids_raw = raw.get("track_ids", [])
    track_ids = sorted({t for t in ids_raw if _int(t)} if isinstance(ids_raw, list) else set())
    if not isinstance(ids_raw, list) or not all(_int(t) for t in ids_raw):
        problems.append(
            f"{where}.cameras[{cam!r}].track_ids: expected a list of integers, got "
            f"{_short(ids_raw)}; only the integers kept"
        )
    first = raw.get("first_time_s")
    last = raw.get("last_time_s")
    return CameraSpan(
        frames=frames,
        first_time_s=float(first) if _finite(first) else (ranges[0][0] if ranges else None),
        last_time_s=float(last) if _finite(last) else (ranges[-1][1] if ranges else None),
        ranges=ranges,
        track_ids=track_ids,
    )


def _parse_entries(summary: dict, problems: list[str]) -> list[Entry]:
    entries: list[Entry] = []
    seen: set[str] = set()
    for section in ("identities", "groups"):
        block = summary.get(section, {})
        if block is None:
            continue
        if not isinstance(block, dict):
            problems.append(
                f"summary.json: {section}: expected an object of labels, got {_short(block)}; "
                "left out"
            )
            continue
        for label, raw in block.items():
            where = f"summary.json: {section}[{label!r}]"
            if label in seen:
                problems.append(f"{where}: the label is also in identities; shown once")
                continue
            if not isinstance(raw, dict):
                problems.append(f"{where}: expected an object, got {_short(raw)}; left out")
                continue
            cams_raw = raw.get("cameras", {})
            if not isinstance(cams_raw, dict):
                problems.append(
                    f"{where}.cameras: expected an object, got {_short(cams_raw)}; left out"
                )
                cams_raw = {}
            cams = {}
            for cam, span_raw in cams_raw.items():
                span = _parse_span(where, cam, span_raw, problems)
                if span is not None:
                    cams[cam] = span
            total = raw.get("total_frames")
            if not _int(total) or total < 0:
                total = sum(s.frames for s in cams.values())
            if label == "unknown":
                kind = "unknown"
            elif section == "groups" or _group_number(label) is not None:
                kind = "group"
            else:
                kind = "person"
            seen.add(label)
            entries.append(Entry(label, kind, cams, total))
    return entries


def _cameras(summary: dict, entries: list[Entry], problems: list[str]) -> dict[str, dict]:
    """Camera name -> its summary entry (an empty dict for cameras only the identities name)."""
    raw = summary.get("cameras", {})
    cams: dict[str, dict] = {}
    if not isinstance(raw, dict):
        problems.append(f"summary.json: cameras: expected an object, got {_short(raw)}")
        raw = {}
    for name, info in raw.items():
        if not isinstance(info, dict):
            problems.append(
                f"summary.json: cameras[{name!r}]: expected an object, got {_short(info)}"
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


def _camera_seconds(info: dict) -> float | None:
    fps, n = info.get("fps"), info.get("frames_expected")
    if _finite(fps) and fps > 0 and _int(n) and n > 0:
        return n / fps
    return None


# ------------------------------------------------------------------------------------------------
# reading tracks.db


def _open_store(path: Path, problems: list[str], notes: list[str]) -> Store | None:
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
                if _int(tid) and isinstance(ident, str):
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
                if not _int(tid) or not _int(rank):
                    continue
                store.thumb_index.setdefault((str(cam), tid), []).append(
                    (
                        rank,
                        float(quality) if _finite(quality) else None,
                        frame if _int(frame) else None,
                        size if _int(size) else 0,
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


_DECLARES = "its JPEG header declares"


def thumbnail_header_problem(data) -> str | None:
    """None when ``data`` may be decoded as a thumbnail: JPEG whose header (read without decoding, by the photo
    reader's parser, :func:`jaxface.images.image_header`) declares 1 to MAX_THUMB_PIXELS pixels; else why not
    (``'not JPEG data...'``, ``'its JPEG header declares W x H pixels...'``). Call it before any decode of a
    stored thumbnail."""
    if not isinstance(data, bytes) or len(data) < 4 or data[:3] != b"\xff\xd8\xff":
        return "not JPEG data"
    header = image_header(data)
    if header is None or header.format != "JPEG":
        return "not JPEG data (no frame header)"
    w, h = header.width, header.height
    if w < 1 or h < 1 or w * h > MAX_THUMB_PIXELS:
        return (
            f"{_DECLARES} {w} x {h} pixels, not 1 to {MAX_THUMB_PIXELS} "
            f"(jaxface stores 112 x 112 crops; refused without decoding)"
        )
    return None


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


def _fill_thumbnails(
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
                    if why.startswith(_DECLARES):
                        huge.append(f"{where}: {why}")
                    else:
                        not_jpeg.append(where)
                    continue
                quality = row[1] if _finite(row[1]) else None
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


# ------------------------------------------------------------------------------------------------
# rendering

_CSS = """
:root { --bar: #1f6fb4; --group: #b4591f; --unk: #777; --line: #ddd; --label: 11em; }
* { box-sizing: border-box; }
body { font-family: "DejaVu Sans", Arial, Helvetica, sans-serif; margin: 0 auto; max-width: 72em;
  padding: 1em 1.5em 3em; color: #222; background: #fafafa; line-height: 1.35; }
h1 { font-size: 1.6em; margin: 0.3em 0; }
h2 { font-size: 1.3em; margin-top: 1.6em; border-bottom: 2px solid #333; padding-bottom: 0.2em; }
h3 { font-size: 1.15em; margin: 0 0 0.3em; overflow-wrap: anywhere; }
table { border-collapse: collapse; margin: 0.4em 0; font-size: 0.92em; }
th, td { border: 1px solid var(--line); padding: 0.2em 0.5em; text-align: left; vertical-align: top;
  overflow-wrap: anywhere; }
th { background: #eee; white-space: nowrap; overflow-wrap: normal; }
td.n { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap;
  overflow-wrap: normal; }
td.w { white-space: nowrap; overflow-wrap: normal; }
details table th { white-space: normal; }
.banner { padding: 0.6em 0.9em; border-radius: 4px; margin: 0.6em 0; }
.warn { background: #fff3cd; border: 1px solid #e0c060; }
.bad { background: #fde2e2; border: 1px solid #d08080; }
.ok { background: #e3f4e3; border: 1px solid #80b080; }
.card { background: #fff; border: 1px solid #ccc; border-radius: 6px; padding: 0.8em 1em;
  margin: 0.9em 0; }
.kind { color: #555; font-size: 0.9em; margin-bottom: 0.4em; }
.stats { margin: 0.2em 0 0.5em; }
.stats b { font-variant-numeric: tabular-nums; }
.thumbs { display: flex; flex-wrap: wrap; gap: 6px; margin: 0.5em 0; }
.thumbs figure { margin: 0; font-size: 0.72em; color: #555; text-align: center; width: 96px; }
.thumbs figcaption { overflow: hidden; text-overflow: ellipsis; white-space: nowrap; }
.thumbs img { width: 96px; height: 96px; object-fit: cover; display: block; border: 1px solid #999;
  background: #eee; }
.none { color: #777; font-style: italic; font-size: 0.9em; }
.tl { margin: 0.6em 0 0.2em; font-size: 0.85em; }
.lane { display: flex; align-items: center; height: 22px; }
.lane .cam { width: var(--label); flex: none; overflow: hidden; text-overflow: ellipsis;
  white-space: nowrap; padding-right: 0.5em; }
.lane .track { position: relative; flex: 1; height: 16px; background: #eef1f5;
  border-left: 1px solid #999; border-right: 1px solid #999; }
.track i { position: absolute; top: 1px; bottom: 1px; min-width: 2px; background: var(--bar); }
.group .track i { background: var(--group); }
.unknown .track i { background: var(--unk); }
.axis { position: relative; margin-left: var(--label); height: 1.6em; border-top: 1px solid #999;
  color: #555; }
.axis span { position: absolute; top: 0; transform: translateX(-50%); white-space: nowrap;
  padding-top: 2px; }
.axis span::before { content: ""; position: absolute; left: 50%; top: -1px; height: 5px;
  border-left: 1px solid #999; }
.axis span.last { transform: translateX(-100%); }
.axis span.last::before { left: 100%; }
.axis span.first { transform: none; }
.axis span.first::before { left: 0; }
nav a { margin-right: 1em; }
.muted { color: #666; font-size: 0.88em; }
"""


def _stat(label: str, value: str) -> str:
    return f"<span>{_esc(label)} <b>{value}</b></span>"


def _timeline(e: Entry, cameras: list[str], axis_s: float) -> str:
    res = axis_s / TIMELINE_BINS
    hours = axis_s >= 3600

    def when(t: float) -> str:
        return f"{t:.1f} s" if axis_s < 600 else _clock(t, hours)

    lanes = []
    for cam in cameras:
        span = e.cameras.get(cam)
        bars = []
        if span is not None:
            for a, b in _merge(span.ranges, res):
                left = 100.0 * min(a, axis_s) / axis_s
                width = 100.0 * (min(b, axis_s) - min(a, axis_s)) / axis_s
                # one short element per bar: a lane holds up to TIMELINE_BINS + 1 of them
                bars.append(
                    f'<i style="left:{left:.2f}%;width:{width:.2f}%" '
                    f'title="{when(a)}-{when(b)}"></i>'
                )
        lanes.append(
            f'<div class="lane"><span class="cam" title="{_esc(cam)}">{_esc(cam)}</span>'
            f'<div class="track" aria-label="{_esc(cam)}">{"".join(bars)}</div></div>'
        )
    return f'<div class="tl">{"".join(lanes)}{_axis(axis_s)}</div>'


def _axis_label(t: float, axis_s: float) -> str:
    """Seconds on an axis under a minute, min:ss under an hour, h:mm:ss beyond."""
    if axis_s < 60:
        return f"{t:.1f}".rstrip("0").rstrip(".") + " s"
    return _clock(t, axis_s >= 3600)


def _axis(axis_s: float) -> str:
    step = _tick_step(axis_s)
    hours = axis_s >= 3600
    ticks = []
    t = 0.0
    while t <= axis_s + 1e-9:
        ticks.append(t)
        t += step
    parts = []
    for i, t in enumerate(ticks):
        cls = ' class="first"' if i == 0 else ""
        if t > 0 and axis_s - t < 0.06 * axis_s:
            # a tick close to the end would collide with the end label
            continue
        label = _axis_label(t, axis_s)
        parts.append(f'<span{cls} style="left:{100.0 * t / axis_s:.3f}%">{label}</span>')
    parts.append(f'<span class="last" style="left:100%">{_axis_label(axis_s, axis_s)}</span>')
    unit = "h:mm:ss" if hours else "min:ss" if axis_s >= 60 else "seconds"
    tip = f"time from the start of each camera ({unit})"
    return f'<div class="axis" title="{tip}">{"".join(parts)}</div>'


def _card(e: Entry, index: int, cameras: list[str], axis_s: float, store: Store | None) -> str:
    title = e.label if e.label else "(empty name)"
    if e.kind == "person":
        kind = "gallery person"
    elif e.kind == "group":
        kind = "group of faces not in the gallery (one unenrolled person, as grouped)"
    else:
        kind = "faces that could not be named or grouped (no usable face)"
    seen_on = [c for c in cameras if c in e.cameras]
    stats = " &middot; ".join(
        [
            _stat("total time", _esc(_duration(e.seconds))),
            _stat("cameras", f"{len(seen_on)}"),
            _stat("frames", f"{e.total_frames}"),
            _stat("tracks", f"{e.num_tracks}"),
        ]
    )
    rows = []
    for cam in seen_on:
        s = e.cameras[cam]
        ids = ", ".join(str(t) for t in s.track_ids[:MAX_TRACK_IDS])
        if len(s.track_ids) > MAX_TRACK_IDS:
            ids += f" &hellip; and {len(s.track_ids) - MAX_TRACK_IDS} more"
        first = _duration(s.first_time_s) if s.first_time_s is not None else "?"
        last = _duration(s.last_time_s) if s.last_time_s is not None else "?"
        rows.append(
            f"<tr><td>{_esc(cam)}</td><td class=n>{_esc(first)}</td><td class=n>{_esc(last)}</td>"
            f"<td class=n>{_esc(_duration(s.seconds))}</td><td class=n>{s.frames}</td>"
            f"<td>{ids}</td></tr>"
        )
    table = (
        "<table><tr><th>camera</th><th>first seen</th><th>last seen</th><th>time</th>"
        f"<th>frames</th><th>track ids</th></tr>{''.join(rows)}</table>"
        if rows
        else '<p class="none">seen on no camera</p>'
    )
    if e.thumbs:
        figs = []
        for t in e.thumbs:
            uri = "data:image/jpeg;base64," + base64.b64encode(t.jpeg).decode("ascii")
            cap = f"#{t.track_id} {t.camera}"  # the track first: a long camera name is cut
            tip = f"camera {t.camera}, track {t.track_id}" + (
                f", frame {t.frame}" if t.frame is not None else ""
            )
            if t.quality is not None:
                tip += f", quality {t.quality:.2f}"
            figs.append(
                f'<figure><img src="{uri}" alt="{_esc(tip)}" title="{_esc(tip)}" '
                'width="96" height="96">'
                f"<figcaption>{_esc(cap)}</figcaption></figure>"
            )
        more = ""
        if e.thumbs_available > len(e.thumbs):
            why = "page budget reached" if e.thumbs_cut_by_budget else "best first"
            more = (
                f'<p class="muted">{len(e.thumbs)} of {e.thumbs_available} face crops shown '
                f"({why}; "
                f"at most {MAX_THUMBS_PER_LABEL} per card, the best crop of each track first)</p>"
            )
        thumbs = f'<div class="thumbs">{"".join(figs)}</div>{more}'
    elif store is None or not store.has_thumbnails:
        thumbs = '<p class="none">no thumbnails (no track store)</p>'
    elif e.thumbs_cut_by_budget:
        thumbs = '<p class="none">thumbnails left out: the page budget for images is used up</p>'
    else:
        thumbs = '<p class="none">no face crops stored for these tracks</p>'
    return (
        f'<section class="card {e.kind}" id="c{index}"><h3>{_esc(title)}</h3>'
        f'<div class="kind">{_esc(kind)}</div><div class="stats">{stats}</div>{thumbs}'
        f"{_timeline(e, cameras, axis_s)}{table}</section>"
    )


def _camera_table(
    cams: dict[str, dict], entries: list[Entry], errors: list[dict], store: Store | None
) -> str:
    rows = []
    for name, info in cams.items():
        people = sum(1 for e in entries if e.kind == "person" and name in e.cameras)
        groups = sum(1 for e in entries if e.kind == "group" and name in e.cameras)
        if store is not None and store.tracks_per_camera:
            tracks = store.tracks_per_camera.get(name, 0)
        else:
            ids = set()
            for e in entries:
                if name in e.cameras:
                    ids.update(e.cameras[name].track_ids)
            tracks = len(ids)
        errs = [x for x in errors if x.get("camera") == name]
        fatal = any(x.get("fatal") is True for x in errs)
        frames = info.get("frames_expected")
        size = info.get("size")
        size_text = (
            f"{size[0]}x{size[1]}"
            if isinstance(size, list) and len(size) == 2 and all(_int(v) for v in size)
            else "?"
        )
        fps = info.get("fps")
        secs = _camera_seconds(info)
        err_text = f"{len(errs)}" + (" (camera failed)" if fatal else "")
        rows.append(
            "<tr>"
            f"<td>{_esc(name)}</td><td>{_esc(info.get('path', '?'))}</td>"
            f"<td class=w>{_esc(info.get('kind', '?'))}</td><td class=n>{_esc(size_text)}</td>"
            f"<td class=n>{_esc(f'{fps:.2f}' if _finite(fps) else '?')}</td>"
            f"<td class=n>{_esc(frames if _int(frames) else '?')}</td>"
            f"<td class=n>{_esc(_duration(secs) if secs is not None else '?')}</td>"
            f"<td class=n>{tracks}</td><td class=n>{people}</td><td class=n>{groups}</td>"
            f'<td class="n{" bad" if errs else ""}">{_esc(err_text)}</td>'
            "</tr>"
        )
    return (
        "<table><tr><th>camera</th><th>input</th><th>kind</th><th>size</th><th>fps</th>"
        "<th>frames</th><th>duration</th><th>tracks</th><th>people</th><th>groups</th>"
        f"<th>errors</th></tr>{''.join(rows)}</table>"
    )


def _run_table(run, store: Store | None) -> str:
    rows = []
    if isinstance(run, dict):
        for k in sorted(run, key=str)[:40]:
            v = run[k]
            if isinstance(v, str | int | float | bool) or v is None:
                rows.append(f"<tr><th>{_esc(k)}</th><td>{_esc(v)}</td></tr>")
    if store is not None:
        for k in sorted(store.meta)[:20]:
            v = store.meta[k]
            v = v if len(v) <= 300 else v[:297] + "..."
            rows.append(f"<tr><th>{_esc(k)} ({STORE_NAME})</th><td>{_esc(v)}</td></tr>")
    if not rows:
        return ""
    return "<details><summary>run metadata</summary><table>" + "".join(rows) + "</table></details>"


def _errors_table(errors: list[dict]) -> str:
    if not errors:
        return ""
    rows = "".join(
        f"<tr><td>{_esc(x.get('camera', '?'))}</td>"
        f"<td>{'yes' if x.get('fatal') is True else 'no'}</td>"
        f"<td>{_esc(x.get('error', x))}</td></tr>"
        for x in errors[:500]
    )
    more = (
        f"<p>&hellip; and {len(errors) - 500} more in {SUMMARY_NAME}</p>"
        if len(errors) > 500
        else ""
    )
    return (
        f'<h2 id="errors">Errors during the run ({len(errors)})</h2>'
        f"<table><tr><th>camera</th><th>fatal</th><th>error</th></tr>{rows}</table>{more}"
    )


def render(
    summary: dict,
    store: Store | None,
    problems: list[str],
    notes: list[str],
    title: str = "jaxface run",
) -> str:
    """The page for a parsed summary and an opened store (or None); problems met are appended."""
    entries = _parse_entries(summary, problems)
    cams = _cameras(summary, entries, problems)
    if store is not None and store.con is not None and store.has_thumbnails:
        ordered = _ordered(entries)
        _fill_thumbnails(store, ordered, problems, notes)
    errors_raw = summary.get("errors", [])
    if not isinstance(errors_raw, list):
        problems.append(f"summary.json: errors: expected a list, got {_short(errors_raw)}")
        errors_raw = []
    errors = [x if isinstance(x, dict) else {"error": x} for x in errors_raw]
    camera_names = list(cams)
    axis_s = max(
        [s for s in (_camera_seconds(i) for i in cams.values()) if s is not None]
        + [b for e in entries for sp in e.cameras.values() for _, b in sp.ranges]
        + [1.0]
    )
    status = summary.get("status", "?")
    status_text = _esc(status)
    if status == "complete" and not errors:
        banner = f'<div class="banner ok">Run status: <b>{status_text}</b>.</div>'
    elif status == "complete":
        banner = (
            f'<div class="banner warn">Run status: <b>{status_text}</b>, with {len(errors)} '
            'error(s): see <a href="#errors">errors</a>.</div>'
        )
    else:
        why = (
            "the run is still going: this page shows what it had written when the page was made"
            if status == "running"
            else "the run did not finish: this page shows what it had written when it stopped"
        )
        banner = f'<div class="banner bad">Run status: <b>{status_text}</b>: {why}.</div>'
    people = [e for e in _ordered(entries) if e.kind == "person"]
    groups = [e for e in _ordered(entries) if e.kind == "group"]
    unknown = [e for e in entries if e.kind == "unknown"]
    index = {id(e): i for i, e in enumerate(_ordered(entries))}

    def cards(items):
        if not items:
            return '<p class="none">none</p>'
        return "".join(_card(e, index[id(e)], camera_names, axis_s, store) for e in items)

    def links(items):
        return " ".join(
            f'<a href="#c{index[id(e)]}">{_esc(e.label or "(empty name)")}</a>' for e in items[:200]
        )

    shown = problems[:MAX_PROBLEMS_SHOWN]
    prob_html = ""
    if problems:
        more = (
            f"<li>&hellip; and {len(problems) - MAX_PROBLEMS_SHOWN} more</li>"
            if len(problems) > MAX_PROBLEMS_SHOWN
            else ""
        )
        prob_html = (
            f'<div class="banner bad"><b>Problems in the run folder\'s data ({len(problems)})</b>'
            f"<ul>{''.join(f'<li>{_esc(p)}</li>' for p in shown)}{more}</ul></div>"
        )
    note_html = "".join(f'<div class="banner warn">{_esc(n)}</div>' for n in notes)
    generated = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    body = [
        f"<h1>{_esc(title)}</h1>",
        f'<p class="muted">report generated {generated} from {SUMMARY_NAME}'
        f"{' and ' + STORE_NAME if store is not None else ''}; "
        f"{len(camera_names)} camera(s), timeline axis {_esc(_duration(axis_s))}</p>",
        banner,
        prob_html,
        note_html,
        "<nav>"
        f'<a href="#people">people ({len(people)})</a><a href="#groups">groups ({len(groups)})</a>'
        f'<a href="#unknown">unknown</a><a href="#cameras">cameras ({len(camera_names)})</a>'
        + ('<a href="#errors">errors</a>' if errors else "")
        + "</nav>",
        _run_table(summary.get("run"), store),
        f'<h2 id="cameras">Cameras ({len(camera_names)})</h2>',
        _camera_table(cams, entries, errors, store),
        _errors_table(errors),
        f'<h2 id="people">People ({len(people)})</h2>',
        f'<p class="muted">{links(people)}</p>' if people else "",
        cards(people),
        f'<h2 id="groups">Groups of unenrolled people ({len(groups)})</h2>',
        f'<p class="muted">{links(groups)}</p>' if groups else "",
        cards(groups),
        '<h2 id="unknown">Unknown</h2>',
        cards(unknown),
    ]
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta http-equiv="Content-Security-Policy" content="default-src \'none\'; '
        "img-src data:; style-src 'unsafe-inline'\">"
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{_esc(title)}</title><style>{_CSS}</style></head>\n<body>\n"
        + "\n".join(p for p in body if p)
        + "\n</body></html>\n"
    )


def _ordered(entries: list[Entry]) -> list[Entry]:
    """Page order: people by total time (longest first), then groups by number, then unknown."""
    people = sorted((e for e in entries if e.kind == "person"), key=lambda e: (-e.seconds, e.label))
    groups = sorted(
        (e for e in entries if e.kind == "group"),
        key=lambda e: (_group_number(e.label) or 0, e.label),
    )
    return people + groups + [e for e in entries if e.kind == "unknown"]


# ------------------------------------------------------------------------------------------------
# the entry points


def build_report(out_dir) -> Report:
    """Reads OUTDIR's summary.json and tracks.db and returns the page with the problems met.

    Raises:
        ReportError: summary.json is missing, unreadable or not a JSON object.
    """
    out = Path(out_dir)
    summary = load_summary(out / SUMMARY_NAME)
    problems: list[str] = []
    notes: list[str] = []
    store = _open_store(out / STORE_NAME, problems, notes)
    try:
        page = render(summary, store, problems, notes, title=f"jaxface run: {out.resolve().name}")
    finally:
        if store is not None and store.con is not None:
            store.con.close()
    return Report(page, problems, notes)


def write_report(out_dir, *, problems: list[str] | None = None, warn=True) -> Path:
    """Writes ``OUTDIR/report.html`` atomically and returns its path.

    Problems in the data (a malformed entry, a corrupt tracks.db, a thumbnail that is not a JPEG)
    do not stop the page: they are listed at its top, printed on stderr as warnings
    (``warn=True``) and appended to ``problems`` when a list is given (each as
    ``OUTDIR/<file>: <what was expected, what arrived>``), so the caller can turn them into its
    exit code.

    Raises:
        ReportError: summary.json is missing or unusable, or the page could not be written (nothing
            half-written is left behind: the temporary file is removed).
    """
    out = Path(out_dir)
    report = build_report(out)
    # each problem starts with the name of its file in OUTDIR: say which OUTDIR
    located = [f"{out}{os.sep}{p}" for p in report.problems]
    if problems is not None:
        problems.extend(located)
    if warn:
        for p in located:
            print(displayable(f"warning: report: {p}"), file=sys.stderr)  # a path may hold controls
    target = out / REPORT_NAME
    try:
        write_text_atomically(target, report.html)
    except OSError as exc:
        raise ReportError(f"{target}: cannot be written: {exc.strerror or exc}") from exc
    return target

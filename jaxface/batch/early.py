"""The rows SORT held back before a track was confirmed (the store's tentative table), put back into the final CSVs
under the track's final name (docs/batch.md)."""

import sqlite3
from collections import defaultdict
from pathlib import Path

from jaxface.batch.evidence import BatchError, CsvTracks
from jaxface.gallery import UNKNOWN
from jaxface.rundir import TrackRow, format_row
from jaxface.trackstore import TENTATIVE_TABLE


def load_tentative(db: sqlite3.Connection) -> dict[str, list[tuple]]:
    """The store's tentative boxes per camera, [(frame, track id, x1, y1, x2, y2, detection score)] in frame and
    track id order; {} for a store written before the table existed."""
    tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    if TENTATIVE_TABLE not in tables:
        return {}
    out: dict[str, list[tuple]] = defaultdict(list)
    for cam, frame, tid, x1, y1, x2, y2, score in db.execute(
        f"SELECT camera, frame, track_id, x1, y1, x2, y2, det_score FROM {TENTATIVE_TABLE} "
        "ORDER BY camera, frame, track_id"
    ):
        out[cam].append((int(frame), int(tid), x1, y1, x2, y2, score))
    return dict(out)


def collect_early_rows(
    db: sqlite3.Connection, out_dir: Path, cameras: dict, csv_tracks: CsvTracks
) -> dict[str, dict[int, list[str]]]:
    """The rows SORT held back while a track was not yet confirmed (its first ``min_hits - 1`` matched frames, and
    those after a re-acquisition), for the tracks the CSVs report: per camera, frame -> CSV lines (placeholder
    identity; the batch pass writes the track's final name). Boxes already in a CSV (a run whose batch pass added
    them) are not added twice, so relabelling gives what the first pass gave. ``csv_tracks`` is extended with the
    added rows (span, row count, and which tracks share a frame), so names, groups and the ``tracks`` table see the
    tracks as the rewritten CSVs hold them. Tracks never reported get nothing, as in SORT."""

    tentative = load_tentative(db)
    out: dict[str, dict[int, list[str]]] = {}
    for cam, info in cameras.items():
        rows = tentative.get(cam)
        if not rows:
            continue
        path = out_dir / info["csv"]
        on_frame: dict[int, set[int]] = defaultdict(set)  # frame -> track ids with a row
        with open(path, encoding="utf-8") as f:
            for number, line in enumerate(f, 1):
                head = line.split(",", 2)
                try:
                    on_frame[int(head[0])].add(int(head[1]))
                except (ValueError, IndexError) as exc:
                    raise BatchError(
                        f"{path} line {number}: frame and track id must be integers"
                    ) from exc
        added: dict[int, list[str]] = defaultdict(list)
        for frame, tid, x1, y1, x2, y2, score in rows:
            key = (cam, tid)
            if key not in csv_tracks.rows or tid in on_frame[frame]:
                continue
            for other in on_frame[frame]:
                a, b = sorted((other, tid))
                csv_tracks.together.add(((cam, a), (cam, b)))
            on_frame[frame].add(tid)
            csv_tracks.first[key] = min(csv_tracks.first[key], frame)
            csv_tracks.last[key] = max(csv_tracks.last[key], frame)
            csv_tracks.rows[key] += 1
            added[frame].append(
                format_row(TrackRow(frame, tid, (x1, y1, x2, y2), float(score), UNKNOWN, -1.0))
            )
        if added:
            out[cam] = dict(added)
    return out


def with_early_rows(lines, early: dict[int, list[str]] | None):
    """(line number, line) of a CSV's lines (in frame order, as the job writes them) with each frame's early rows
    after that frame's own rows (in track id order); early rows get line number 0."""
    pending = sorted(early or {})
    k = 0
    for number, line in enumerate(lines, 1):
        try:
            frame = int(line.split(",", 1)[0]) if k < len(pending) else None
        except ValueError:  # the caller's parser names the line
            frame = None
        while frame is not None and k < len(pending) and pending[k] < frame:
            for extra in early[pending[k]]:
                yield 0, extra
            k += 1
        yield number, line
    for f in pending[k:]:
        for extra in early[f]:
            yield 0, extra

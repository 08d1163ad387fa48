"""The batch pass's writing (docs/batch.md): :func:`finalize` decides every track's label and writes the final CSVs,
``summary.json`` and the ``tracks`` table as one change; :func:`recover` finishes or undoes one that was
interrupted; :func:`restore_online` puts the job's own CSVs back for ``--resume``.

New CSVs and ``summary.json`` are written into ``.jaxface_batch/`` (each synced, then the folder), then the
``tracks`` table and the batch id commit in one SQLite transaction (the commit point), then the files are moved
into place. An interrupted pass is rolled forward (committed) or back (not committed) by the next one, so the CSVs,
the summary and the store always agree."""

import hashlib
import json
import os
import shutil
import sys
import time
import uuid
from collections import defaultdict
from pathlib import Path

from jaxface._fs import fsync_dir, write_text_atomically
from jaxface.batch.early import collect_early_rows, with_early_rows
from jaxface.batch.evidence import (
    BatchError,
    load_evidence,
    parse_csv_line,
    read_csv_tracks,
    thumbnail_exposure,
)
from jaxface.batch.grouping import MIN_GROUP_QUALITY, GroupingRule
from jaxface.batch.naming import NAME_GROUPS, VOTE_MAX_YAW, decide
from jaxface.batch.report import write_report
from jaxface.gallery import GROUP_PREFIX, UNKNOWN
from jaxface.quality import FRONTALNESS
from jaxface.rundir import (
    BATCH_PLAN,
    FINAL_MANIFEST,
    ONLINE_DIR,
    PENDING_DIR,
    SUMMARY_FILE,
    RunFolderError,
    SummaryBuilder,
    SummaryRow,
    file_digest,
    load_summary,
    member,
    read_json,
    record_outputs,
    summary_cameras,
    summary_text,
    with_identity,
)
from jaxface.trackstore import (
    STORE_FILE,
    THUMBNAILS_PER_TRACK,
    StoreError,
    open_store,
    store_meta,
)


def recover(out_dir: str | Path) -> str | None:
    """Finish or undo an interrupted batch pass: roll forward when its batch id was committed in the store, else
    remove its pending files. Returns 'rolled forward', 'rolled back' or None (nothing pending)."""
    out_dir = Path(out_dir)
    pending = out_dir / PENDING_DIR
    if not pending.exists():
        return None
    committed = None
    if (out_dir / STORE_FILE).is_file():
        db = open_store(out_dir)
        committed = store_meta(db).get("batch_id")
        db.close()
    if pending.is_symlink() or not pending.is_dir():
        raise BatchError(
            f"{pending}: an interrupted batch pass's folder is a link or not a folder; jaxface leaves it alone "
            "(remove it to go on)"
        )
    try:
        plan = read_json(member(pending, BATCH_PLAN, "batch pass's plan"), what="batch pass's plan")
    except (OSError, RunFolderError):
        plan = None
    if isinstance(plan, dict) and plan.get("id") == committed:
        files = plan.get("files")
        if not isinstance(files, list):
            raise BatchError(f"{pending / BATCH_PLAN}: 'files' should be a list of file names")
        # every name is checked before anything moves: a plan naming a path outside the folder changes nothing
        moves = [
            (member(pending, n, "file of the batch pass"), member(out_dir, n, "file of the run"))
            for n in files
        ]
        for src, dst in moves:
            if src.exists():
                os.replace(src, dst)
        shutil.rmtree(pending)
        return "rolled forward"
    shutil.rmtree(pending)
    return "rolled back"


def finalize(
    out_dir: str | Path,
    gallery=None,
    threshold: float | None = None,
    online: bool = False,
    group_threshold: float | None = None,
    weighted: bool = False,
    min_group_quality: float = MIN_GROUP_QUALITY,
    keep_online: bool = False,
    early_rows: bool = True,
    name_groups: bool | None = None,
    max_yaw: float | None = VOTE_MAX_YAW,
) -> dict:
    """Decide every track's label from the store, write the ``tracks`` table and rewrite the CSVs and
    ``summary.json`` with the final labels (atomically as a whole; see the module docstring). With
    ``online=True`` only the ``tracks`` table is written, with the online names. ``name_groups`` (default
    NAME_GROUPS): a group close to the tracks of a person the gallery named in this run takes that name
    (:func:`name_groups_from_run`). Returns what it did."""
    t0 = time.perf_counter()
    name_groups = NAME_GROUPS if name_groups is None else bool(name_groups)
    out_dir = Path(out_dir)
    recover(out_dir)
    summary_path = out_dir / SUMMARY_FILE
    try:
        summary = load_summary(out_dir)
    except OSError as exc:
        raise BatchError(f"{summary_path}: cannot read the run's summary ({exc})") from exc
    cameras = summary_cameras(summary, out_dir)
    db = open_store(out_dir, write=True)
    try:
        meta = store_meta(db)
        if gallery is not None:
            gallery.check_compatible(json.loads(meta["recognizer_identity"]))
        if threshold is None:
            threshold = gallery.threshold if gallery is not None else float(meta["threshold"])
        if group_threshold is None:
            group_threshold = float(meta["group_threshold"])
        evidence = load_evidence(db)
        csv_tracks = read_csv_tracks(out_dir, cameras)
        # final names: the rows SORT held back before a track was confirmed join it (docs/batch.md)
        early = (
            collect_early_rows(db, out_dir, cameras, csv_tracks)
            if early_rows and not online
            else {}
        )
        order = list(cameras)
        rule = GroupingRule()
        explain: dict = {}
        decisions = decide(
            evidence,
            csv_tracks,
            gallery,
            threshold,
            group_threshold,
            order,
            weighted,
            min_group_quality,
            name_groups=name_groups,
            max_yaw=max_yaw,
            grouping=rule,
            explain=explain,
        )
        if online:
            for d in decisions.values():
                d.identity, d.similarity = d.online_identity, d.online_similarity
        batch_id = uuid.uuid4().hex
        files = []
        pending = out_dir / PENDING_DIR
        if not online and keep_online:
            _keep_online(out_dir, [info["csv"] for info in cameras.values()])
        if not online:
            pending.mkdir()
            files += _write_final_csvs(out_dir, cameras, decisions, early, summary, keep_online)
            _explain_groups(summary, explain, group_threshold)
        info = {
            "names": "online" if online else "final",
            "id": batch_id,
            "gallery": None if gallery is None else str(Path(gallery.path).resolve()),
            "threshold": threshold,
            "group_threshold": group_threshold,
            "names_quality_weighted": weighted,
            "templates_quality_weighted": True,
            "min_group_quality": min_group_quality,
            "frontalness": FRONTALNESS,
            "vote_max_yaw_deg": max_yaw,
            "clustering": rule.describe(),
            "groups_take_names_from_run": name_groups,
            **_decision_counts(decisions, evidence, early),
            "elapsed_s": round(time.perf_counter() - t0, 3),
        }
        if not online:
            summary.setdefault("run", {})["batch"] = info
            write_text_atomically(pending / SUMMARY_FILE, summary_text(summary))
            files.append(SUMMARY_FILE)
            write_text_atomically(
                pending / BATCH_PLAN, json.dumps({"id": batch_id, "files": files})
            )
            # the pending files' names are durable before the commit point makes them the run's outputs
            fsync_dir(pending)
            fsync_dir(out_dir)
        _commit_store(db, decisions, evidence, csv_tracks, batch_id, info)
    finally:
        db.close()
    if not online:
        recover(out_dir)  # moves the committed files into place
    _write_report(out_dir)
    record_outputs(out_dir)  # the final files: what a later --force may delete
    return info


def _write_final_csvs(out_dir, cameras, decisions, early, summary, keep_online) -> list[str]:
    """Each camera's CSV with the final labels (and the early rows) into PENDING_DIR, and the summary's
    identities and groups from them; returns the files written there (the batch pass's plan)."""
    pending = out_dir / PENDING_DIR
    files, final_sha = [], {}
    builder = SummaryBuilder()
    for cam, info in cameras.items():
        src = out_dir / info["csv"]
        lines = []
        with open(src, encoding="utf-8") as f:
            for number, line in with_early_rows(f, early.get(cam)):
                fields = parse_csv_line(line, src, number)
                d = decisions[(cam, int(fields[1]))]
                lines.append(with_identity(fields, d.identity, d.similarity))
                builder.add(
                    cam,
                    info.get("fps") or 25.0,
                    SummaryRow(int(fields[0]), int(fields[1]), d.identity),
                )
        text = "".join(lines)
        write_text_atomically(pending / info["csv"], text)
        files.append(info["csv"])
        final_sha[info["csv"]] = hashlib.sha256(text.encode("utf-8")).hexdigest()
    if keep_online:  # which final CSVs may be swapped back on --resume (not ones edited since)
        write_text_atomically(out_dir / ONLINE_DIR / FINAL_MANIFEST, json.dumps(final_sha))
    people = builder.to_json({c: i.get("fps") or 25.0 for c, i in cameras.items()})
    summary["identities"] = {k: v for k, v in people.items() if not k.startswith(GROUP_PREFIX)}
    summary["groups"] = {
        k: v
        for k, v in sorted(
            people.items(),
            key=lambda kv: int(kv[0][len(GROUP_PREFIX) :]) if kv[0].startswith(GROUP_PREFIX) else 0,
        )
        if k.startswith(GROUP_PREFIX)
    }
    return files


def _explain_groups(summary: dict, explain: dict, cut: float) -> None:
    """Each group's ``grouping`` entry in the summary: how sure the grouping is (docs/outputs.md)."""
    for label, entry in summary.get("groups", {}).items():
        how = explain.get(label)
        if how is None:
            continue

        def r(x):
            return None if x is None else round(float(x), 4)

        entry["grouping"] = {
            "tracks": how["tracks"],
            "weakest_link": r(how["weakest_link"]),
            "closest_other": r(how["closest_other"]),
            "cut": r(cut),
        }


def _decision_counts(decisions, evidence, early) -> dict:
    """The counts of the batch pass's report: tracks, names, groups, recognitions, early rows."""
    return {
        "tracks_named_from_run": sum(d.named_from_run for d in decisions.values()),
        "tracks": len(decisions),
        "named_tracks": sum(
            1
            for d in decisions.values()
            if d.identity not in ("", UNKNOWN) and not d.identity.startswith(GROUP_PREFIX)
        ),
        "groups": len(
            {d.identity for d in decisions.values() if d.identity.startswith(GROUP_PREFIX)}
        ),
        "recognitions": sum(len(e.steps) for e in evidence.values()),
        "early_rows": sum(len(v) for rows in early.values() for v in rows.values()),
    }


def _commit_store(db, decisions, evidence, csv_tracks, batch_id: str, info: dict) -> None:
    """The store's commit point: the ``tracks`` table, each track's best thumbnails ranked (the rest dropped) and
    the batch id that makes the pending files final (:func:`recover`)."""
    # best first by face quality x exposure (a dark crop shows little even of a good face; the names and groups
    # never use exposure)
    thumbs = sorted(
        db.execute("SELECT rowid, camera, track_id, quality, step, jpeg FROM thumbnails"),
        key=lambda r: (
            r[1],
            r[2],
            -float(r[3] or 0.0) * max(thumbnail_exposure(r[5]), 0.01),
            r[4],
        ),
    )
    with db:  # the commit point
        db.execute("DELETE FROM tracks")
        db.executemany(
            "INSERT INTO tracks VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            [
                (
                    cam,
                    tid,
                    csv_tracks.first[(cam, tid)],
                    csv_tracks.last[(cam, tid)],
                    csv_tracks.rows[(cam, tid)],
                    d.online_identity,
                    d.identity,
                    d.similarity,
                    len(evidence[(cam, tid)].steps) if (cam, tid) in evidence else 0,
                    max(evidence[(cam, tid)].quality) if (cam, tid) in evidence else None,
                )
                for (cam, tid), d in decisions.items()
            ],
        )
        ranks, drop, seen = [], [], defaultdict(int)
        for rowid, cam, tid, *_ in thumbs:
            r = seen[(cam, tid)]
            seen[(cam, tid)] += 1
            if r < THUMBNAILS_PER_TRACK and (cam, tid) in decisions:
                ranks.append((r, rowid))
            else:
                drop.append((rowid,))
        db.executemany("UPDATE thumbnails SET rank = ? WHERE rowid = ?", ranks)
        db.executemany("DELETE FROM thumbnails WHERE rowid = ?", drop)
        db.executemany(
            "INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)",
            [("batch_id", batch_id), ("batch", json.dumps(info))],
        )


def _keep_online(out_dir: Path, csvs: list[str]) -> None:
    keep = out_dir / ONLINE_DIR
    if keep.exists():
        shutil.rmtree(keep)
    keep.mkdir()
    for name in csvs:
        try:
            os.link(out_dir / name, keep / name)
        except OSError:  # a file system without hard links
            shutil.copy2(out_dir / name, keep / name)


def _link(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def restore_online(out_dir: str | Path):
    """Put the job's own CSVs back (after finishing or undoing a pending batch pass), so that ``--resume`` of a
    finished run sees the files its checkpoint recorded. Returns None when there were none, else ``undo()`` (puts
    the final CSVs back: the resume was refused) and ``done()`` (forget the final ones) functions."""
    out_dir = Path(out_dir)
    keep = out_dir / ONLINE_DIR
    if keep.is_symlink() or not keep.is_dir():
        return None  # a link is never followed: the job's check of the CSVs then decides
    try:
        recover(out_dir)
    except StoreError:
        shutil.rmtree(out_dir / PENDING_DIR, ignore_errors=True)
    try:
        manifest = read_json(keep / FINAL_MANIFEST, what="manifest of the final CSVs")
    except (OSError, RunFolderError):
        manifest = None
    if not isinstance(manifest, dict):
        manifest = None
    names = sorted(f.name for f in keep.iterdir() if f.name != FINAL_MANIFEST)
    if any((keep / n).is_symlink() or not (keep / n).is_file() for n in names):
        return None  # not the job's own CSVs as the batch pass kept them
    # a CSV edited since the batch pass wrote it is left for the job's check to refuse
    for n in names:
        try:
            digest = file_digest(out_dir / n)
        except OSError:  # missing, or a link (never read through)
            digest = None
        if manifest is None or manifest.get(n) != digest:
            return None
    aside = out_dir / f"{ONLINE_DIR}.final"
    if aside.exists():
        shutil.rmtree(aside)
    aside.mkdir()
    for n in names:
        if (out_dir / n).exists():
            _link(out_dir / n, aside / n)
        os.replace(keep / n, out_dir / n)

    def undo():
        for n in names:
            _link(out_dir / n, keep / n)
            if (aside / n).exists():
                os.replace(aside / n, out_dir / n)
        shutil.rmtree(aside, ignore_errors=True)

    def done():
        shutil.rmtree(aside, ignore_errors=True)
        shutil.rmtree(keep, ignore_errors=True)

    return undo, done


def _write_report(out_dir: Path) -> None:
    try:
        write_report(out_dir)
    except Exception as exc:  # the report is a view; a failure there must not undo the names
        print(f"warning: writing the report page failed: {exc}", file=sys.stderr)

"""The track store's sink: :class:`StoreSink` wraps the job's output sink (:class:`jaxface.job.sinks.DirectorySink`)
with the same interface (begin / write / error / checkpoint / finish), every call passed on, and writes
``OUTDIR/tracks.db`` beside it (schema: :mod:`jaxface.trackstore`, docs/batch.md): every recognition with its
embedding and face quality, the best thumbnails per track, the boxes of tracks not reported yet.
"""

import json
import shutil
import sqlite3
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np

import jaxface
from jaxface.gallery import default_threshold
from jaxface.job.cameras import processed_hw
from jaxface.quality import FRONTALNESS, frontalness, pose_frontalness5, size_term
from jaxface.rundir import ONLINE_DIR, STORE_FILE
from jaxface.trackstore import (
    SCHEMA_VERSION,
    TENTATIVE_TABLE,
    THUMBNAILS_PER_TRACK,
    StoreError,
    create_store,
    open_store,
    thumbnail_jpeg,
)


class StoreSink:
    """Wraps the job's DirectorySink: passes every call on and writes ``tracks.db`` beside it. When the job
    completes, ``batch_ready`` says the store is whole: the caller (:func:`jaxface.run.run_with_store`) then runs
    the batch pass. ``online=True`` is recorded for it (the online names stay in the CSVs and the summary; the store
    is still written, so ``jaxface relabel`` can name the run later).

    ``swap_back(out_dir)``: on ``--resume``, called before the folder is verified; it puts the job's own CSVs back
    where the batch pass replaced them and returns ``(undo, done)`` (or None when there was nothing to put back):
    ``undo()`` when the resume is refused, ``done()`` when it goes on (:func:`jaxface.batch.restore_online`)."""

    def __init__(self, inner, pipe, online: bool = False, swap_back=None, per_step=None):
        self.inner = inner
        self.pipe = pipe
        self.online = online
        # recognitions at each step (the engine's per-step path): --online's, unless the caller says otherwise
        self.per_step = online if per_step is None else bool(per_step)
        self.swap_back = swap_back
        self.batch_ready = False
        self.out_dir = Path(inner.out_dir)
        self.db: sqlite3.Connection | None = None
        self.infos = []
        self._pending: dict[
            int, list
        ] = {}  # camera index -> [(track_id, step, frame, quality, box)]
        self._best: dict[
            tuple[str, int], list[float]
        ] = {}  # (camera, track) -> best qualities so far
        # (step, rows) of each add_faces call whose embeddings have not come yet, oldest first
        self._awaiting: deque[tuple[int, list]] = deque()
        self.enabled = True
        self.tentative = True  # record the boxes of not yet reported tracks (see add_tentative)
        self.store_s = (
            0.0  # time spent writing the store during the job (recognitions, thumbnails, commits)
        )

    # what run_job and the task sink read of the wrapped DirectorySink
    @property
    def checkpoint_every(self) -> int:
        return self.inner.checkpoint_every

    @property
    def errors(self) -> list:
        return self.inner.errors

    @property
    def path(self) -> Path:
        return self.out_dir / STORE_FILE

    # -- the sink interface --
    def begin(self, infos, meta, resume: bool):
        # a finished run: its CSVs as the job wrote them (the checkpoint's) go back first, and return to their
        # final names when the resume is refused
        swap = self.swap_back(self.out_dir) if resume and self.swap_back is not None else None
        try:
            restored = self.inner.begin(infos, meta, resume)
        except BaseException:
            if swap is not None:
                swap[0]()
            raise
        if swap is not None:
            swap[1]()
        self.infos = infos
        self.names = [i.name for i in infos]
        # boxes are found at each camera's processing size (meta["processing"], the job's automatic or given
        # scale), and the store keeps them in input pixels; without that record, the config's one scale

        cfg = self.pipe.config
        processed = ((meta or {}).get("processing") or {}).get("cameras") or {}
        self.scale_back = []
        for i in infos:
            size = (processed.get(i.name) or {}).get("processed_size")
            if size:
                w, h = int(size[0]), int(size[1])
            else:
                h, w = processed_hw(i.height, i.width, 1.0 if cfg.scale is None else cfg.scale)
            self.scale_back.append((i.width / w, i.height / h))
        if restored is not None and self.path.is_file():
            try:
                self.db = open_store(self.out_dir, write=True)
            except StoreError as exc:
                print(f"warning: {exc}; final names are skipped for this run", file=sys.stderr)
                self.enabled = False
                return restored
            step = int(restored[0]["step"])
            with self.db:
                self.db.execute("DELETE FROM recognitions WHERE step >= ?", (step,))
                self.db.execute("DELETE FROM thumbnails WHERE step >= ?", (step,))
                self.db.execute("DELETE FROM tracks")
                self._resume_tentative(step)
            for cam, tid, q in self.db.execute("SELECT camera, track_id, quality FROM thumbnails"):
                self._best.setdefault((cam, tid), []).append(q)
            for v in self._best.values():
                v.sort(reverse=True)
        elif restored is not None:
            print(
                f"warning: {self.out_dir} has no {STORE_FILE} from before the checkpoint (an older jaxface?); "
                "the rest of this run keeps online names",
                file=sys.stderr,
            )
            self.enabled = False
            return restored
        else:
            shutil.rmtree(self.out_dir / ONLINE_DIR, ignore_errors=True)
            self.db = create_store(self.path, self._meta(meta))
        with self.db:
            self.db.executemany(
                "INSERT OR REPLACE INTO cameras VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                [
                    (i.name, c, i.path, i.fps, i.width, i.height, *self.scale_back[c])
                    for c, i in enumerate(infos)
                ],
            )
        return restored

    def _resume_tentative(self, step: int) -> None:
        """--resume: drop the tentative boxes of the steps that run again; a store from before the ``tentative``
        table gets none for this run (the batch pass then adds no early rows, as before)."""
        tables = {
            r[0] for r in self.db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")
        }
        if TENTATIVE_TABLE in tables:
            self.db.execute(f"DELETE FROM {TENTATIVE_TABLE} WHERE step >= ?", (step,))
        else:
            print(
                f"warning: {self.path} has no {TENTATIVE_TABLE} table (an older jaxface); the batch pass adds no "
                f"rows before a track is confirmed (--min-hits) for this run",
                file=sys.stderr,
            )
            self.tentative = False

    def add_tentative(self, step: int, rows) -> None:
        """The pipeline's hook (``FacePipeline.rows_for_step``): ``rows`` per camera index, each
        [(track_id, frame, (x1, y1, x2, y2) input pixels, detection score)] of the live, not (yet) reported tracks
        matched to a detection on this step (:meth:`jaxface.job.engine.Engine.tentative_rows`)."""
        if self.db is None or not self.tentative:
            return
        t0 = time.perf_counter()
        data = [
            (self.names[c], int(tid), int(step), int(frame), float(score), *map(float, box))
            for c, cam_rows in enumerate(rows)
            for tid, frame, box, score in cam_rows
        ]
        if data:
            self.db.executemany(
                f"INSERT INTO {TENTATIVE_TABLE} VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)", data
            )
        self.store_s += time.perf_counter() - t0

    def _meta(self, meta: dict) -> dict:

        rec = self.pipe.recognizer.identity
        gallery = self.pipe.gallery
        return {
            "schema_version": SCHEMA_VERSION,
            "jaxface_version": jaxface.__version__,
            "recognizer": rec["recognizer"],
            "recognizer_identity": json.dumps(rec),
            "embedding_size": str(rec["embedding_size"]),
            "gallery": "" if gallery is None else str(Path(gallery.path).resolve()),
            "threshold": repr(float(self.pipe.threshold)),
            "group_threshold": repr(float(default_threshold(rec["variant"]))),
            "config": json.dumps(meta.get("config", {}), default=str),
            "started": str(meta.get("started", "")),
        }

    @property
    def defers_recognitions(self) -> bool:
        """Whether the job may hand this sink a step's recognitions in two halves (:meth:`add_faces` at the step,
        :meth:`add_embeddings` later) and its rows after that without the frame (thumbnails come from
        :meth:`frame` at the step): the default mode, without ``--online`` and without ``--video`` (which draws the
        rows on the frames); a segment's store (recording only) batches too."""
        return not self.per_step and not getattr(self.inner, "video", False)

    def add_recognitions(self, step, keys, embeddings, detections) -> None:
        """The pipeline's hook: ``keys`` [(camera index, track id, detection index)], ``embeddings`` (N, D),
        ``detections`` the step's host detections (processed pixels)."""
        self.add_faces(step, keys, detections)
        self.add_embeddings(step, embeddings)

    def add_faces(self, step, keys, detections) -> None:
        """The first half of :meth:`add_recognitions`, at the step: each face's box, landmarks and quality, and the
        thumbnails it earns (cut by :meth:`frame` or :meth:`write` from this step's frame); the rows wait for
        :meth:`add_embeddings` of the same step."""
        if self.db is None:
            return
        t0 = time.perf_counter()
        rows = []
        # the step's faces at once (the pose solver is vectorised over faces)
        lmks = np.asarray([detections.landmarks[c, d] for c, _, d in keys], np.float64)
        fronts = (
            (pose_frontalness5(lmks) if FRONTALNESS == "pose" else frontalness(lmks))
            if len(keys)
            else []
        )
        for (c, tid, d), frontal in zip(keys, fronts):
            box = np.asarray(detections.boxes[c, d], np.float64)
            lmk = np.asarray(detections.landmarks[c, d], np.float64)
            score = float(detections.scores[c, d])
            face_px = float(np.sqrt(max(box[2] - box[0], 0) * max(box[3] - box[1], 0)))
            frontal = float(frontal)
            quality = float(np.clip(score, 0, 1) * size_term(face_px) * frontal)  # face_quality
            sx, sy = self.scale_back[c]
            s = np.array([sx, sy, sx, sy])
            in_box = box * s
            in_lmk = (lmk * np.array([sx, sy])).astype("<f4")
            frame = step + 1
            rows.append(
                (
                    self.names[c],
                    int(tid),
                    int(step),
                    frame,
                    score,
                    *(float(v) for v in in_box),
                    face_px,
                    in_lmk.tobytes(),
                    frontal,
                    quality,
                )
            )
            best = self._best.setdefault((self.names[c], int(tid)), [])
            if len(best) < THUMBNAILS_PER_TRACK or quality > best[-1]:
                best.append(quality)
                best.sort(reverse=True)
                del best[THUMBNAILS_PER_TRACK:]
                self._pending.setdefault(c, []).append((int(tid), int(step), frame, quality, box))
        self._awaiting.append((int(step), rows))
        self.store_s += time.perf_counter() - t0

    def add_embeddings(self, step, embeddings) -> None:
        """The second half of :meth:`add_recognitions`: the embeddings (N, D) of the faces of the oldest
        :meth:`add_faces` call not completed yet (of ``step``), in the same order; their rows go to the store."""
        if self.db is None:
            return
        if not self._awaiting:
            raise ValueError(
                f"step {step}: embeddings of {len(embeddings)} faces, but no faces await them"
            )
        at, rows = self._awaiting.popleft()
        if at != int(step) or len(rows) != len(embeddings):
            raise ValueError(
                f"step {step}: {len(embeddings)} embeddings, but the oldest faces awaiting theirs are "
                f"{len(rows)} of step {at}"
            )
        if not rows:
            return
        t0 = time.perf_counter()
        self.db.executemany(
            "INSERT INTO recognitions VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            [(*r, np.asarray(e, "<f4").tobytes()) for r, e in zip(rows, embeddings)],
        )
        self.store_s += time.perf_counter() - t0

    def write(self, c: int, rows, frame=None, scale: float = 1.0):
        self.inner.write(c, rows, frame, scale)
        # the job writes a camera's rows right after the step's recognitions: the crops come from this frame
        self.frame(c, frame, rows[0].frame if rows else None)

    def frame(self, c: int, frame, rows_frame: int | None = None) -> None:
        """Cut the thumbnails that camera ``c``'s faces of this step earned (:meth:`add_faces`) from its frame.
        ``rows_frame``: the frame number of the camera's rows at this step (None when it has none); the thumbnails
        are skipped when that is not the frame those faces were seen on (a runner that reorders)."""
        pending = self._pending.pop(c, None)
        if pending and rows_frame is not None and rows_frame != pending[0][2]:
            pending = None
        if pending and frame is not None and self.db is not None:
            t0 = time.perf_counter()
            self.db.executemany(
                "INSERT INTO thumbnails VALUES (?, ?, -1, ?, ?, ?, ?)",
                [
                    (self.names[c], tid, fr, q, thumbnail_jpeg(frame, box), step)
                    for tid, step, fr, q, box in pending
                ],
            )
            self.store_s += time.perf_counter() - t0

    def error(self, camera: str, message: str, fatal: bool):
        self.inner.error(camera, message, fatal)

    def checkpoint(self, step: int, state, identities):
        if self.db is not None:
            t0 = time.perf_counter()
            self.db.commit()  # rows of steps < step; a resume deletes anything later
            self._forget_dead(identities)
            self.store_s += time.perf_counter() - t0
        self.inner.checkpoint(step, state, identities)

    def _forget_dead(self, identities) -> None:
        """Keep the best-quality lists of live tracks only (flat memory over long footage): a track that has
        ended is never recognised again, and the job's identity evidence holds exactly the live recognised
        tracks, (camera index, track id) -> evidence."""
        live = getattr(identities, "tracks", None)
        if not isinstance(live, dict):
            return
        keep = {(self.names[c], int(t)) for c, t in live if 0 <= c < len(self.names)}
        for key in [k for k in self._best if k not in keep]:
            del self._best[key]

    def finish(self, status: str, report: dict):
        report["store_s"] = round(self.store_s, 3)
        self.inner.finish(status, report)
        if self.db is None:
            return
        try:
            self.db.commit()
        except sqlite3.Error as exc:
            self.batch_failed(report, f"writing {self.path} failed: {exc}", status)
            return
        self.db.close()
        self.db = None
        self.batch_ready = status == "complete" and self.enabled

    def batch_failed(self, report, message, status):
        """Say in the summary (and on stderr) that the batch pass failed: the outputs keep the online names."""
        print(f"error: {message}; the outputs keep the online names", file=sys.stderr)
        self.inner.errors.append({"camera": "*", "error": message, "fatal": False})
        report["errors"] = report.get("errors", 0) + 1
        try:
            self.inner._write_summary(status, report)
        except OSError:
            pass


def attach_store(pipe, sink, online: bool = False, swap_back=None, per_step=None) -> StoreSink:
    """The job's DirectorySink with a track store beside it (what ``run_to_directory`` uses by default)."""
    return StoreSink(sink, pipe, online=online, swap_back=swap_back, per_step=per_step)

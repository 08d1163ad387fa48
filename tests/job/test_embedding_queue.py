"""The default mode's embeddings batched across steps (jaxface.job.embedding_queue): a face's embedding does not
depend on the faces embedded with it, and a run that batches gives the outputs of the per-step path (CSVs, names,
groups, the store's recognitions, thumbnails and tentative boxes), with several canvas groups, flushes at
checkpoints and batches smaller than a step's faces."""

import json
import sqlite3
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import job_outputs, require_shared

from jaxface.gallery import Gallery
from jaxface.images import read_image
from jaxface.job import embedding_queue, loop
from jaxface.job.config import EMBED_BATCH
from jaxface.job.engine import Engine
from jaxface.job.steps import align_for_network, embed_network_inputs
from jaxface.pipeline import FacePipeline
from jaxface.video import open_source

FRAMES = 30


@pytest.fixture(scope="module")
def footage(tmp_path_factory):
    """Two cameras of two canvas sizes (two compiled groups): the hamilton clip at 640x360 and a YouTube Faces clip
    (320x240), as frame folders."""
    root = tmp_path_factory.mktemp("footage")
    video = require_shared("data", "videos", "fr_short_hamilton_clip.mp4")
    ytf = require_shared("data", "youtube_faces", "Aaron_Guiel")
    clip = next(p for p in sorted(ytf.iterdir()) if p.is_dir())
    folders = {"ham": root / "ham", "ytf": root / "ytf"}
    for f in folders.values():
        f.mkdir()
    for index, frame, _ in open_source(str(video), "ham").frames(0, FRAMES):
        cv2.imwrite(str(folders["ham"] / f"{index:04d}.png"), frame)
    for index, frame, _ in open_source(str(clip), "ytf").frames(0, FRAMES):
        cv2.imwrite(str(folders["ytf"] / f"{index:04d}.png"), frame)
    return folders


@pytest.fixture(scope="module")
def pipe(weights_dir, footage, tmp_path_factory):
    """A pipeline with a two-person gallery: Obama (a photo of ../shared/data/identities) and Aaron Guiel (the
    first frame of the YouTube Faces camera, so that its track is named while the job runs)."""
    bare = FacePipeline(None, weights_dir)
    path = tmp_path_factory.mktemp("gallery") / "two.db"
    gallery = Gallery.create(path, bare.recognizer.identity)
    photos = sorted(require_shared("data", "identities", "obama").iterdir())
    for name, image in (
        ("obama", read_image(photos[0])[0]),
        ("aaron_guiel", read_image(sorted(footage["ytf"].iterdir())[0])[0]),
    ):
        det = bare.detector.detect([image])[0]
        assert len(det) >= 1, name
        emb = bare.recognizer.embed_image(image, det.landmarks[:1])
        gallery.add_photo(name, emb[0], name)
    gallery.close()
    return FacePipeline(path, weights_dir)


def test_a_faces_embedding_does_not_depend_on_its_companions(pipe, footage):
    """Real faces (hamilton frames, their detected landmarks) aligned in buckets of 8 and 32 and embedded alone,
    all together, in reverse order and after other faces: every embedding bit for bit the same."""
    frames = np.stack([read_image(p)[0] for p in sorted(footage["ham"].iterdir())[:2]])
    dets = pipe.detector.detect(list(frames))
    faces = [(c, d) for c in range(2) for d in range(len(dets[c]))]
    assert len(faces) >= 4, faces
    config, params, chunk = (
        pipe.recognizer.config,
        pipe.recognizer.params,
        pipe.recognizer.chunk_size,
    )

    def inputs(order, width):
        cams = np.zeros(width, np.int32)
        lmk = np.zeros((width, 1, 5, 2), np.float32)
        valid = np.zeros((width, 1), bool)
        for j, (c, d) in enumerate(order):
            cams[j], lmk[j, 0], valid[j, 0] = c, dets[c].landmarks[d], True
        x, ok = align_for_network(
            jnp.asarray(frames),
            jnp.asarray(cams),
            jnp.asarray(lmk),
            jnp.asarray(valid),
            config=config,
        )
        return np.asarray(x)[: len(order)], np.asarray(ok)[: len(order)]

    def embed(x, ok):
        batch = np.zeros((EMBED_BATCH, *x.shape[1:]), np.float32)
        mask = np.zeros(EMBED_BATCH, bool)
        batch[: len(x)], mask[: len(x)] = x, ok
        out = embed_network_inputs(
            params, batch, mask, jnp.int32(len(x)), config=config, chunk_size=chunk
        )
        return np.asarray(out)[: len(x)]

    x8, ok8 = inputs(faces, 8 if len(faces) <= 8 else 32)
    x32, _ = inputs(faces, 32)
    np.testing.assert_array_equal(x8, x32)  # alignment: the bucket does not matter
    together = embed(x8, ok8)
    assert ok8.all() and np.allclose(np.linalg.norm(together, axis=1), 1.0, atol=1e-5)
    alone = np.concatenate([embed(x8[j : j + 1], ok8[j : j + 1]) for j in range(len(faces))])
    reverse = embed(x8[::-1], ok8[::-1])[::-1]
    after = embed(np.concatenate([x8[::-1], x8]), np.concatenate([ok8, ok8]))[len(faces) :]
    for other in (alone, reverse, after):
        np.testing.assert_array_equal(together, other)


def _store(out: Path) -> dict:
    with sqlite3.connect(out / "tracks.db") as db:
        cols = [r[1] for r in db.execute("PRAGMA table_info(recognitions)")]
        assert cols[-1] == "embedding", cols
        rec = db.execute("SELECT * FROM recognitions ORDER BY camera, step, track_id").fetchall()
        thumbs = db.execute("SELECT * FROM thumbnails ORDER BY camera, track_id, frame").fetchall()
        tentative = db.execute("SELECT * FROM tentative ORDER BY camera, track_id, step").fetchall()
    return {"recognitions": rec, "thumbnails": thumbs, "tentative": tentative}


def _run(pipe, footage, out: Path, **kw) -> dict:
    report = pipe.run(
        [str(footage["ham"]), str(footage["ytf"])], out, names=["ham", "ytf"], progress=False, **kw
    )
    assert report["status"] == "complete", report
    return json.loads((out / "summary.json").read_text())


@pytest.mark.slow
def test_batched_embeddings_give_the_per_step_outputs(pipe, footage, tmp_path, monkeypatch):
    """The same job with the per-step path (batching switched off) and batched in batches of 8 (smaller than some
    steps' faces) with a checkpoint every 7 steps: the same CSVs, names, groups, thumbnails and tentative boxes,
    and the same recognitions, their embeddings equal to float32 rounding (the per-step program's bucket of 8 and
    the batch's differ in the last bits, as today's buckets 8 and 32 do)."""
    with monkeypatch.context() as m:
        m.setattr(Engine, "batches_embeddings", lambda self, sink: False)
        per_step = _run(pipe, footage, tmp_path / "per_step", checkpoint_every=7)
    queues = []

    class SmallQueue(embedding_queue.EmbeddingQueue):
        def __init__(self, engine):
            super().__init__(engine, batch=8)
            queues.append(self)

        def take(self):
            self.taken = getattr(self, "taken", 0) + 1
            return super().take()

    monkeypatch.setattr(loop, "EmbeddingQueue", SmallQueue)
    batched = _run(pipe, footage, tmp_path / "batched", checkpoint_every=7)
    assert len(queues) == 1 and queues[0].taken >= FRAMES // 7, "the run did not batch"
    assert batched["run"]["faces_embedded"] == per_step["run"]["faces_embedded"] > 8
    assert job_outputs(tmp_path / "batched") == job_outputs(tmp_path / "per_step")
    a, b = _store(tmp_path / "per_step"), _store(tmp_path / "batched")
    assert a["thumbnails"] == b["thumbnails"] and a["tentative"] == b["tentative"]
    assert [r[:-1] for r in a["recognitions"]] == [r[:-1] for r in b["recognitions"]]
    ea = np.array([np.frombuffer(r[-1], "<f4") for r in a["recognitions"]])
    eb = np.array([np.frombuffer(r[-1], "<f4") for r in b["recognitions"]])
    np.testing.assert_allclose(ea, eb, rtol=0, atol=1e-6)
    assert "aaron_guiel" in batched["identities"], batched["identities"]  # the gallery path ran
    # the job's own CSVs (the online names, kept for --resume and as the fallback of a failed batch pass)
    online = [
        sorted((out / ".jaxface_online").glob("*.csv"))
        for out in (tmp_path / "per_step", tmp_path / "batched")
    ]
    assert len(online[0]) == 2 and [p.read_bytes() for p in online[0]] == [
        p.read_bytes() for p in online[1]
    ]
    assert b"aaron_guiel" in online[1][1].read_bytes()


def test_online_and_video_keep_the_per_step_path(pipe, tmp_path):
    """--online (names decided while the job runs) and --video (rows drawn on their frames) cannot wait for a
    batch: the track store says so, and the engine then embeds at each step."""
    from jaxface.job.sinks import DirectorySink
    from jaxface.job.store_sink import StoreSink

    def store(online, video):
        return StoreSink(
            DirectorySink(tmp_path / f"o{online}v{video}", video=video), pipe, online=online
        )

    assert pipe.batches_embeddings(store(False, False))
    assert not pipe.batches_embeddings(store(True, False))
    assert not pipe.batches_embeddings(store(False, True))
    assert not pipe.batches_embeddings(DirectorySink(tmp_path / "plain"))

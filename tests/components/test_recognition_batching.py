"""A face's embedding and the batch it is embedded in (the premise of gathering faces over cameras, steps or
buckets): in the job's gathered call, every bucket of at least one network chunk (4 faces) gives a face the same
vector bit for bit, whatever its position and companions; the 1- and 2-face buckets and the recogniser's per-camera
call agree to float32 rounding."""

import cv2
import numpy as np
import pytest
from conftest import require_shared

from jaxface.pipeline import FacePipeline


@pytest.fixture(scope="module")
def setup(weights_dir):
    clip = require_shared("data", "videos", "fr_short_hamilton_clip.mp4")
    cap = cv2.VideoCapture(str(clip))
    frames = []
    for _ in range(60):
        ok, f = cap.read()
        assert ok
        frames.append(f)
    cap.release()
    frames = np.stack(frames[::15])  # 4 "cameras"
    pipe = FacePipeline(None, weights_dir)
    faces = [
        (c, lm) for c, d in enumerate(pipe.detector.detect(list(frames))) for lm in d.landmarks
    ]
    assert len(faces) >= 6, len(faces)
    return pipe, frames, faces


def _embed(pipe, frames, faces, width):
    cams = np.zeros((width,), np.int32)
    lmk = np.zeros((width, 1, 5, 2), np.float32)
    valid = np.zeros((width, 1), bool)
    for j, (c, lm) in enumerate(faces):
        cams[j], lmk[j, 0], valid[j, 0] = c, lm, True
    import jax.numpy as jnp

    return pipe._embed_gathered(jnp.asarray(frames), cams, lmk, valid)[: len(faces), 0]


def test_embedding_is_independent_of_bucket_position_and_companions(setup):
    """Buckets of at least the network's chunk (4 faces) run the same chunk program, so a face's vector is the
    same bit for bit in any of them, at any position, with any companions; the 1- and 2-face buckets are other
    programs (no chunking), equal to float32 rounding."""
    pipe, frames, faces = setup
    faces = faces[:8]
    assert pipe.recognizer.chunk_size == 4
    ref = _embed(pipe, frames, faces, 8)
    assert np.allclose(np.linalg.norm(ref, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(_embed(pipe, frames, faces, 16), ref)
    order = np.random.default_rng(0).permutation(len(faces))
    np.testing.assert_array_equal(_embed(pipe, frames, [faces[i] for i in order], 16), ref[order])
    shifted = _embed(pipe, frames, [faces[0]] * 3 + faces, 16)[3:]  # other chunk boundaries
    np.testing.assert_array_equal(shifted, ref)
    alone = np.stack([_embed(pipe, frames, [f], 1)[0] for f in faces])
    assert np.abs(alone - ref).max() < 2e-4
    assert np.sum(alone * ref, axis=1).min() > 0.9999995


def test_gathered_call_equals_the_per_camera_call(setup):
    pipe, frames, faces = setup
    k = max(sum(1 for c, _ in faces if c == cam) for cam in range(len(frames)))
    lmk = np.zeros((len(frames), k, 5, 2), np.float32)
    valid = np.zeros((len(frames), k), bool)
    slot = [0] * len(frames)
    for c, lm in faces:
        lmk[c, slot[c]], valid[c, slot[c]] = lm, True
        slot[c] += 1
    per_camera = pipe.recognizer.embed(frames, lmk, valid)
    gathered = _embed(pipe, frames, faces, 16)
    expected = np.concatenate([per_camera[c, : slot[c]] for c in range(len(frames))])
    # another program (frames per camera, a (C, K) batch): equal to float32 rounding, not bit for bit
    np.testing.assert_allclose(gathered, expected, atol=2e-6)
    assert np.all(np.sum(gathered * expected, axis=1) > 0.999999)

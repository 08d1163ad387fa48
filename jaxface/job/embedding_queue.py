"""The default mode's embeddings, batched across steps: :class:`EmbeddingQueue`.

Recognitions arrive a few per step (the tracks that are new, or due for their periodic re-recognition), and a network
run on a handful of faces costs several times what the same faces cost in a batch. In the default (batch) mode nothing
needs a face's embedding before its step's rows are written, so the job aligns each step's faces at their step (the
frames are not kept) and embeds them together once ``EMBED_BATCH`` have gathered, or at a checkpoint or the end of
the job; the loop (:mod:`jaxface.job.loop`) then finishes the held steps in order (their recognitions, names and rows),
exactly as the per-step path would have. The network always runs on batches of ``EMBED_BATCH`` rows (only the chunks
holding faces are computed), so a face's embedding does not depend on which faces came with it."""

import time

import jax
import numpy as np

from jaxface.job.config import EMBED_BATCH


class EmbeddingQueue:
    """Aligned faces waiting for their embeddings, in the order they were added."""

    def __init__(self, engine, batch: int = EMBED_BATCH):
        self.engine = engine
        self.batch = int(batch)
        self._device: list[tuple] = []  # (inputs, ok, n) still on the device (the newest step's)
        self._host: list[tuple[np.ndarray, np.ndarray]] = []  # trimmed to their faces, on the host
        self.pending = 0

    def add(self, frames_device, flat, detections) -> None:
        """Align the faces ``flat`` [(camera, slot, detection index)] of this step's frames now (dispatched; the
        result is fetched on the next ``add`` or ``take``, when it is long done)."""
        if not flat:
            return
        t0 = time.perf_counter()
        self._fetch()
        inputs, ok = self.engine.align_for_network(frames_device, flat, detections)
        self._device.append((inputs, ok, len(flat)))
        self.pending += len(flat)
        self.engine.timings["embed_s"] += time.perf_counter() - t0

    def _fetch(self) -> None:
        for inputs, ok, n in self._device:
            inputs, ok = jax.device_get((inputs, ok))
            self._host.append((np.asarray(inputs[:n]), np.asarray(ok[:n])))
        self._device = []

    def full(self) -> bool:
        return self.pending >= self.batch

    def take(self) -> np.ndarray:
        """The embeddings (N, D) of every queued face, in order; the queue is empty afterwards."""
        t0 = time.perf_counter()
        self._fetch()
        parts, self._host, total = self._host, [], self.pending
        self.pending = 0
        size = self.engine.recognizer.embedding_size
        if not parts:
            return np.zeros((0, size), np.float32)
        inputs = np.concatenate([p[0] for p in parts])
        ok = np.concatenate([p[1] for p in parts])
        out = np.zeros((total, size), np.float32)
        for start in range(0, total, self.batch):
            count = min(self.batch, total - start)
            x = np.zeros((self.batch, *inputs.shape[1:]), inputs.dtype)
            m = np.zeros((self.batch,), bool)
            x[:count], m[:count] = inputs[start : start + count], ok[start : start + count]
            out[start : start + count] = self.engine.embed_network_inputs(x, m, count)[:count]
        self.engine.timings["embed_s"] += time.perf_counter() - t0
        return out

"""The engine of the online pass: detector, recogniser, gallery and tracker loaded once, and every call of the
compiled programs (:mod:`jaxface.job.steps`, the recogniser's ``embed_faces``, the optional onnxruntime backend).

:class:`Engine` is what the loop (:func:`jaxface.job.loop.run_job`) and the scale engines drive; the public
:class:`jaxface.FacePipeline` is an Engine that also runs whole jobs (``process``, ``run``)."""

import time
from collections import defaultdict
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import tracking
from jaxface.camera_sharding import CameraSharding
from jaxface.detector import FaceDetector
from jaxface.gallery import Gallery
from jaxface.job.config import EMBED_BUCKETS, UNKNOWN, PipelineConfig
from jaxface.job.identities import TrackIdentities
from jaxface.job.loop import run_job
from jaxface.job.sinks import MemorySink
from jaxface.job.steps import (
    _align_gathered,
    _embed_gathered,
    align_for_network,
    detect_track_step,
    embed_network_inputs,
    heads_track_step,
    predict_track_step,
)
from jaxface.models.idnet import idnet_embed, load_idnet
from jaxface.recognizer import Recognizer, bucket_size
from jaxface.rundir import TrackRow


class Engine:
    """Detector, recogniser, gallery and tracker, loaded once and compiled once for a camera layout."""

    def __init__(
        self,
        gallery=None,
        weights: str | Path | None = None,
        recognizer: str = "mobilefacenet",
        detector: str = "retinaface",
        config: PipelineConfig = PipelineConfig(),
    ):
        self.config = config
        self.detector = FaceDetector(weights, detector, config.detector_config())
        self.recognizer = Recognizer(weights, recognizer)
        if gallery is None or isinstance(gallery, Gallery):
            self.gallery = gallery
        else:
            self.gallery = Gallery.open(gallery, self.recognizer.identity)
        if self.gallery is not None:
            self.gallery.check_compatible(self.recognizer.identity)
        self.threshold = (
            config.threshold
            if config.threshold is not None
            else (self.gallery.threshold if self.gallery is not None else 1.0)
        )
        self.sort_config = config.sort_config()
        # (OrtDetector, OrtRecognizer) with backend "onnxruntime" (jaxface.ort_backend)
        self.ort = None
        if config.backend == "onnxruntime":
            from jaxface.ort_backend import OrtDetector, OrtRecognizer, require

            require()
            self.ort = (
                OrtDetector.from_detector(self.detector),
                OrtRecognizer.from_recognizer(self.recognizer),
            )
        self.timings = defaultdict(float)
        self.idnet = None
        if config.idnet is not None:
            try:
                self.idnet = load_idnet(config.idnet)
            except (FileNotFoundError, ValueError) as exc:
                raise ValueError(f"identity network {config.idnet}: {exc}") from exc

    def new_identities(self) -> "TrackIdentities":
        return TrackIdentities(self.config.idnet_link_threshold, self.config.idnet_memory_frames)

    def restore_identities(self, data: dict) -> "TrackIdentities":
        """The identity evidence saved by ``TrackIdentities.to_json`` (a job's checkpoint)."""
        return TrackIdentities.from_json(data)

    # ---- the compiled pieces ------------------------------------------------------------------------------------
    def _detect_track(self, frames, sizes, cam_valid, state):
        if getattr(self, "ort", None) is not None:
            return self._detect_track_ort(frames, sizes, cam_valid, state)
        dc = self.detector.config
        params = self.detector.params
        # several local devices (JAX_NUM_CPU_DEVICES=2): the camera axis split over a mesh (jaxface.camera_sharding)
        # the real camera count: frames placed by frames_to_device may carry the mesh's padding cameras
        shard = self._camera_sharding(int(sizes.shape[0]))
        if shard is not None:
            params = shard.params(params)
            frames, sizes, cam_valid = shard.frames(frames, sizes, cam_valid)
            state = shard.state_in(state, partial(tracking.init_state, self.sort_config))
        state, out = detect_track_step(
            params,
            frames,
            sizes,
            cam_valid,
            jnp.float32(dc.min_score),
            jnp.float32(dc.nms_iou),
            state,
            model_config=self.detector.model_config,
            sort_config=self.sort_config,
            pre_nms_topk=dc.pre_nms_topk,
            max_faces=dc.max_faces,
        )
        if shard is not None:
            state, out = shard.state_out(state), shard.outputs(out)
        return state, out

    def frames_to_device(self, frames):
        """A step's frames (C, H, W, 3) where its compiled step runs, in one host-to-device copy: split over the
        camera mesh when there is one (with the mesh's padding cameras after the real ones, see
        jaxface.camera_sharding), else on the default device."""
        shard = (
            None if getattr(self, "ort", None) is not None else self._camera_sharding(len(frames))
        )
        return jnp.asarray(frames) if shard is None else shard.put_frames(frames)

    def _camera_sharding(self, num_cameras: int):
        """The job's camera mesh for this camera count (None: one device, or ``shard_cameras`` off)."""
        if not getattr(self, "shard_cameras", True):
            return None
        cache = self.__dict__.setdefault("_camera_shardings", {})
        if num_cameras not in cache:
            cache[num_cameras] = CameraSharding.for_cameras(num_cameras)
        return cache[num_cameras]

    def _detect_track_ort(self, frames, sizes, cam_valid, state):
        """The onnxruntime backend's step: heads from onnxruntime, then the jitted decoding + NMS + SORT."""
        dc = self.detector.config
        frames = np.asarray(frames)
        heads = self.ort[0].heads(frames, np.asarray(sizes))
        return heads_track_step(
            *heads,
            sizes,
            cam_valid,
            jnp.float32(dc.min_score),
            jnp.float32(dc.nms_iou),
            state,
            canvas_hw=tuple(frames.shape[1:3]),
            model_config=self.detector.model_config,
            sort_config=self.sort_config,
            pre_nms_topk=dc.pre_nms_topk,
            max_faces=dc.max_faces,
        )

    def _embed_gathered_ort(self, frames_device, cams, landmarks, valid) -> np.ndarray:
        """The onnxruntime backend's embeddings: alignment jitted in JAX, the network in onnxruntime on the valid
        crops only; (N, 1, D), zeros where no face."""
        crops, ok = jax.device_get(
            _align_gathered(
                frames_device,
                jnp.asarray(cams),
                jnp.asarray(landmarks),
                jnp.asarray(valid),
                crop_hw=tuple(self.recognizer.config.input_size),
            )
        )
        n, k = ok.shape
        flat, ok = crops.reshape(n * k, *crops.shape[2:]), ok.reshape(-1)
        out = np.zeros((n * k, self.recognizer.embedding_size), np.float32)
        if ok.any():
            out[ok] = self.ort[1].embed(flat[ok])
        return out.reshape(n, k, -1)

    def _embed_gathered(self, frames_device, cams, landmarks, valid) -> np.ndarray:
        """Embeddings of N faces, face j taken from camera ``cams[j]``: (N, 1, D)."""
        if getattr(self, "ort", None) is not None:
            return self._embed_gathered_ort(frames_device, cams, landmarks, valid)
        params, (frames_device,) = self._on_embedding_device(frames_device)
        return np.asarray(
            _embed_gathered(
                params,
                frames_device,
                jnp.asarray(cams),
                jnp.asarray(landmarks),
                jnp.asarray(valid),
                config=self.recognizer.config,
                chunk_size=self.recognizer.chunk_size,
            )
        )

    def _embedding_device(self):
        """Where the job's embeddings run: the last local device when there are several and ``embed_apart`` is on
        (None: where the frames are). With one camera the detection uses only the first device, so the embedding
        of a step overlaps the next step's detection (jaxface.job.loop dispatches that first)."""
        if not getattr(self, "embed_apart", True):
            return None
        devices = jax.local_devices()
        return devices[-1] if len(devices) > 1 else None

    def _on_embedding_device(self, *arrays):
        """The recogniser's params and ``arrays`` where the job's embeddings run (:meth:`_embedding_device`: a
        device of its own, so they run while the next step's detection runs; else where they are)."""
        device = self._embedding_device()
        if device is None:
            return self.recognizer.params, arrays
        return self._recognizer_params_on(device), tuple(jax.device_put(a, device) for a in arrays)

    def _recognizer_params_on(self, device):
        cache = self.__dict__.setdefault("_recognizer_params_by_device", {})
        if device not in cache:
            cache[device] = jax.device_put(self.recognizer.params, device)
        return cache[device]

    def init_state(self, num_cameras: int):
        return tracking.init_state(self.sort_config, num_cameras)

    def _predict_track(self, state, cam_valid):
        """Kalman prediction only (the steps without detection, ``detect_every > 1``) of the cameras with a frame
        (``cam_valid`` (C,) bool)."""
        shard = self._camera_sharding(int(state.next_id.shape[0]))
        if shard is None:
            return predict_track_step(state, jnp.asarray(cam_valid), sort_config=self.sort_config)
        state = shard.state_in(state, partial(tracking.init_state, self.sort_config))
        state, tracks = predict_track_step(
            state, shard.camera_mask(cam_valid), sort_config=self.sort_config
        )
        return shard.state_out(state), shard.outputs(tracks)

    # ---- one step on the host ------------------------------------------------------------------------------------
    def wanted_faces(
        self,
        step_index: int,
        tracks,
        identities: TrackIdentities,
        camera_valid: np.ndarray,
        detector_ran: bool,
        recording: bool,
    ) -> tuple[list[list[tuple[int, int]]], list[tuple[int, int, int]]]:
        """The faces whose tracks need recognition on this step: per camera [(slot, detection index)], and all of
        them flat [(camera, slot, detection index)]. None without a detection, or without a gallery and a sink that
        records (``recording``)."""
        num_cams = tracks.ids.shape[0]
        wanted: list[list[tuple[int, int]]] = [[] for _ in range(num_cams)]
        if not detector_ran or (self.gallery is None and not recording):
            return wanted, []
        full = step_index % self.config.recognize_every == 0
        for c in range(num_cams):
            if not camera_valid[c]:
                continue
            for slot in np.nonzero(tracks.alive[c] & (tracks.det_index[c] >= 0))[0]:
                tid = int(tracks.ids[c, slot])
                if (
                    full
                    or tracks.is_new[c, slot]
                    or not identities.has(c, tid)
                    or (self.config.retry_unknown and not identities.is_known(c, tid))
                ):
                    wanted[c].append((int(slot), int(tracks.det_index[c, slot])))
        return wanted, [(c, slot, d) for c, items in enumerate(wanted) for slot, d in items]

    @staticmethod
    def _gathered(flat, detections, width: int):
        """The cameras, landmarks (N, 1, 5, 2) and mask (N, 1) of ``flat``'s faces, padded to ``width``."""
        cams = np.zeros((width,), np.int32)
        lmk = np.zeros((width, 1, 5, 2), np.float32)
        valid = np.zeros((width, 1), bool)
        for j, (c, _, d) in enumerate(flat[:width]):
            cams[j], lmk[j, 0], valid[j, 0] = c, detections.landmarks[c, d], True
        return cams, lmk, valid

    def recognise(
        self,
        frames_device,
        step_index: int,
        tracks,
        detections,
        identities: TrackIdentities,
        camera_valid: np.ndarray,
        detector_ran: bool,
        on_recognition=None,
    ) -> int:
        """Embed and match the faces whose tracks need recognition on this step; returns how many were embedded.
        ``on_recognition(step, [(camera, track id, detection index)], embeddings (N, D), host detections)``: the
        sink's :meth:`~jaxface.job.sinks.Sink.add_recognitions` (the track store's); with it, faces are embedded even
        without a gallery. (The default mode batches this across steps instead, ``jaxface.job.loop._Loop.hold`` and
        ``flush``: :meth:`wanted_faces` and :meth:`align_for_network` at the step, :meth:`name_faces` when the batch
        is embedded.)"""
        wanted, flat = self.wanted_faces(
            step_index, tracks, identities, camera_valid, detector_ran, on_recognition is not None
        )
        if not flat:
            return 0
        # one crop per wanted face, padded to a bucket: cost follows the faces, not cameras x widest camera
        width = bucket_size(len(flat), EMBED_BUCKETS)
        t0 = time.perf_counter()
        emb = self._embed_gathered(frames_device, *self._gathered(flat, detections, width))[:, 0]
        self.timings["embed_s"] += time.perf_counter() - t0
        if on_recognition is not None:
            on_recognition(
                step_index,
                [(c, int(tracks.ids[c, slot]), d) for c, slot, d in flat],
                emb[: len(flat)],
                detections,
            )
        self.name_faces(flat, tracks, emb[: len(flat)], identities)
        if self.gallery is not None and self.idnet is not None:
            self._add_appearance(
                frames_device,
                wanted,
                bucket_size(max(len(w) for w in wanted), EMBED_BUCKETS),
                detections,
                tracks,
                identities,
            )
        return len(flat)

    def name_faces(self, flat, tracks, embeddings: np.ndarray, identities: TrackIdentities) -> None:
        """The identity evidence of embedded faces ``flat`` [(camera, slot, detection index)]: matched against the
        gallery, or seen with no name when there is none (embedded for the store only)."""
        if self.gallery is None:
            for c, slot, _ in flat:
                identities.add(c, int(tracks.ids[c, slot]), UNKNOWN, -1.0, False)
            return
        result = self.gallery.match(embeddings, self.threshold)
        for (c, slot, _), name, sim, known in zip(
            flat, result.names, result.similarity, result.known
        ):
            identities.add(c, int(tracks.ids[c, slot]), name, float(sim), bool(known))

    # ---- the default mode: embeddings batched across steps ---------------------------------------------------
    def batches_embeddings(self, sink) -> bool:
        """Whether the job embeds its faces in batches across steps (:class:`jaxface.job.embedding_queue.
        EmbeddingQueue`) rather than at each step: only where nothing needs a face's embedding before its rows are
        written, so the outputs are those of the per-step path. Not with the onnxruntime backend, the identity
        network (its per-step whole-frame pass and lost-track memory), ``retry_unknown`` (what is recognised next
        depends on the names) or a sink that cannot take a step's recognitions in two halves (the track store's
        ``add_faces`` / ``add_embeddings`` / ``frame``; ``--online`` and ``--video`` keep the per-step path)."""
        return (
            getattr(self, "ort", None) is None
            and self.idnet is None
            and not self.config.retry_unknown
            and bool(getattr(sink, "defers_recognitions", False))
        )

    def align_for_network(self, frames_device, flat, detections):
        """The recogniser's inputs of ``flat``'s faces (device arrays (W, h, w, 3), (W,); W a bucket >= the faces),
        aligned now from this step's frames, on the device the embeddings run on."""
        width = bucket_size(len(flat), EMBED_BUCKETS)
        cams, lmk, valid = self._gathered(flat, detections, width)
        _, (frames_device,) = self._on_embedding_device(frames_device)
        return align_for_network(
            frames_device,
            jnp.asarray(cams),
            jnp.asarray(lmk),
            jnp.asarray(valid),
            config=self.recognizer.config,
        )

    def embed_network_inputs(self, inputs: np.ndarray, ok: np.ndarray, count: int) -> np.ndarray:
        """Embeddings (N, D) of ``EMBED_BATCH`` rows of :meth:`align_for_network`'s inputs, the first ``count``
        computed."""
        params, (inputs, ok) = self._on_embedding_device(inputs, ok)
        return np.asarray(
            embed_network_inputs(
                params,
                inputs,
                ok,
                jnp.int32(count),
                config=self.recognizer.config,
                chunk_size=self.recognizer.chunk_size,
            )
        )

    def _add_appearance(self, frames_device, wanted, width, detections, tracks, identities) -> None:
        """Identity-network embeddings of the same faces (one whole-frame pass per camera, read out per box)."""
        num_cams = len(wanted)
        boxes = np.zeros((num_cams, width, 4), np.float32)
        lmk = np.zeros((num_cams, width, 5, 2), np.float32)
        valid = np.zeros((num_cams, width), bool)
        for c, items in enumerate(wanted):
            for j, (_, d) in enumerate(items[:width]):
                boxes[c, j], lmk[c, j], valid[c, j] = (
                    detections.boxes[c, d],
                    detections.landmarks[c, d],
                    True,
                )
        params, config = self.idnet
        frames_device = frames_device[:num_cams]  # without the camera mesh's padding, if any
        t0 = time.perf_counter()
        app = np.asarray(
            idnet_embed(
                params,
                config,
                frames_device,
                jnp.asarray(boxes),
                jnp.asarray(valid),
                jnp.asarray(lmk),
                face_boxes=True,
            )
        )
        self.timings["idnet_s"] += time.perf_counter() - t0
        for c, items in enumerate(wanted):
            for j, (slot, _) in enumerate(items[:width]):
                identities.add_appearance(c, int(tracks.ids[c, slot]), app[c, j])

    def rows_for_step(
        self,
        tracks,
        detections,
        identities: TrackIdentities,
        frame_numbers,
        camera_valid,
        scale_back: np.ndarray,
        on_tentative=None,
    ) -> list[list[TrackRow]]:
        """The reported rows of every camera for this step (boxes mapped back to input pixels).
        ``on_tentative(step, rows per camera)``: the sink's :meth:`~jaxface.job.sinks.Sink.add_tentative`, given the
        boxes of the tracks not reported yet (:meth:`tentative_rows`)."""
        out = []
        for c in range(tracks.ids.shape[0]):
            rows = []
            if camera_valid[c]:
                for slot in np.nonzero(tracks.reported[c] & tracks.alive[c])[0]:
                    tid = int(tracks.ids[c, slot])
                    name, sim = identities.identity(c, tid)
                    d = int(tracks.det_index[c, slot])
                    box = tuple(float(v) for v in tracks.boxes_xyxy[c, slot] * scale_back[c])
                    score = (
                        float(detections.scores[c, d])
                        if (detections is not None and d >= 0)
                        else -1.0
                    )
                    lmk = (
                        detections.landmarks[c, d] * scale_back[c][:2]
                        if (detections is not None and d >= 0)
                        else None
                    )
                    rows.append(TrackRow(int(frame_numbers[c]), tid, box, score, name, sim, lmk))
            out.append(rows)
            # a camera without a frame kept its tracker state: none of its tracks ended
            if camera_valid[c]:
                identities.forget_dead(c, {int(i) for i in tracks.ids[c][tracks.alive[c]]})
        hook = on_tentative
        if hook is not None and detections is not None:
            hook(
                identities.step,
                self.tentative_rows(tracks, detections, frame_numbers, camera_valid, scale_back),
            )
        return out

    @staticmethod
    def tentative_rows(tracks, detections, frame_numbers, camera_valid, scale_back) -> list[list]:
        """Per camera, [(track id, frame, box xyxy in input pixels, detection score)] of the live tracks that a
        detection matched (or started) on this step but that SORT does not report (yet): a track's first
        ``min_hits - 1`` frames, and the frames after a re-acquisition before its streak is back. Boxes are the
        track's after the update, as a reported row's."""
        out = []
        for c in range(tracks.ids.shape[0]):
            rows = []
            if camera_valid[c]:
                pending = tracks.alive[c] & ~tracks.reported[c] & (tracks.det_index[c] >= 0)
                for slot in np.nonzero(pending)[0]:
                    d = int(tracks.det_index[c, slot])
                    box = tuple(float(v) for v in tracks.boxes_xyxy[c, slot] * scale_back[c])
                    rows.append(
                        (
                            int(tracks.ids[c, slot]),
                            int(frame_numbers[c]),
                            box,
                            float(detections.scores[c, d]),
                        )
                    )
            out.append(rows)
        return out

    # ---- the whole job ------------------------------------------------------------------------------------------
    def process(self, cameras: list, fps: float = 25.0) -> list[list[TrackRow]]:
        """Run the job on in-memory footage: ``cameras`` is a list of (F, H, W, 3) uint8 BGR arrays (or lists of
        frames, or paths). Returns every reported row of every camera."""
        sink = MemorySink()
        run_job(
            self,
            cameras,
            sink,
            names=[f"camera{i}" for i in range(len(cameras))],
            fps=fps,
            progress=False,
        )
        return sink.rows

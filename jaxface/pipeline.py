"""The multi-camera job: detection, tracking and identity on tracks, one frame of every camera per step.

Layers:

* pure, jitted: :func:`detect_track_step` (uint8 frames of all cameras -> RetinaFace -> SORT step, one compiled
  function) and :func:`predict_track_step` (Kalman prediction only, for ``detect_every > 1``); the recogniser's
  ``embed_faces`` aligns and embeds the faces that need recognition, gathered to a few bucket sizes;
* host side: :class:`TrackIdentities` keeps the identity evidence per track (similarity summed per name), and
  :class:`FacePipeline` orders the calls, feeds the frames and hands the rows to the writers in ``jaxface.outputs``.

Identity on tracks, as the framework does it: a track is recognised when it is born, all live tracks are recognised
again every ``recognize_every`` frames, and in between the identity is read from the track.
"""

import math
import time
from collections import defaultdict
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import tracking
from jaxface.camera_sharding import CameraSharding
from jaxface.detector import (
    DetectorConfig,
    FaceDetections,
    FaceDetector,
    detect_faces,
    detections_from_heads,
)
from jaxface.exported import cached_jit
from jaxface.gallery import Gallery
from jaxface.models.idnet import idnet_embed, load_idnet
from jaxface.ops.align import align_faces, template_for
from jaxface.recognizer import Recognizer, bucket_size, embed_faces
from jaxface.rundir import TrackRow
from jaxface.runner import MemorySink, run_job

UNKNOWN = "unknown"
# the job's face-count buckets: the network runs only the chunks holding faces (embed_faces compute_prefix), so few
# buckets cost little compute and save a trace + compile (or cache load) per bucket in every process
EMBED_BUCKETS = (8, 32, 128)
# Capacity bounds of the compiled step. NMS compares the 4 x max_faces best candidates pairwise, so its memory grows
# with max_faces squared: XLA's temporary buffers per camera (memory_analysis of detect_track_step, max_tracks 64)
# measured 7 MB at max_faces 32 / 256, 37 MB at 1024 and 147 MB at 2048 on 640x360 frames, 68 MB at 1024 and
# 588 MB at 4096 on 1920x1080 (65536 would need ~150 GB per camera). 1024 keeps a batch of 8 full-HD cameras
# under 1 GB; max_tracks is bounded alike (the tracker's cost matrix is max_tracks x max_faces).
MAX_FACES_LIMIT = 1024
MAX_TRACKS_LIMIT = 1024


@dataclass(frozen=True)
class PipelineConfig:
    """Settings of the multi-camera job (validated here, never inside jit)."""

    recognize_every: int = 5  # the framework's full re-recognition period, in frames
    detect_every: int = (
        1  # run the detector every N frames; Kalman prediction carries tracks in between
    )
    min_face_score: float = 0.5
    nms_iou: float = 0.4
    max_faces: int = 32  # per camera and frame
    max_tracks: int = 64  # per camera
    max_age: int = 1  # SORT defaults (Bewley et al. 2016)
    min_hits: int = 3
    iou_threshold: float = 0.3
    threshold: float | None = None  # gallery similarity threshold; None: the gallery's own
    retry_unknown: bool = False  # also recognise, on every frame, tracks that are still unknown
    # resize camera frames by this factor before processing (outputs stay in input pixels); None: each camera's
    # own scale, chosen by the job from the faces of its first frames (jaxface.runner.choose_scale, docs/speed.md)
    scale: float | None = None
    # identity-network option (off by default): appearance embeddings link a new, still unnamed track to a recently
    # lost named track of the same camera
    idnet: str | None = (
        None  # folder of trained identity-network weights (jaxface.idnet_train output)
    )
    idnet_link_threshold: float = 0.9  # cosine similarity of appearance embeddings needed to link
    idnet_memory_frames: int = 125  # how long a lost named track can be linked to (5 s at 25 fps)
    # which runtime runs the two networks: "jax" (XLA, the default) or "onnxruntime" (jaxface.ort_backend: RetinaFace
    # and the recogniser in onnxruntime, decoding/NMS/SORT and alignment still JAX; pip install 'jaxface[onnx]')
    backend: str = "jax"

    def __post_init__(self):
        for name in ("recognize_every", "detect_every", "max_faces", "max_tracks"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        for name, limit in (("max_faces", MAX_FACES_LIMIT), ("max_tracks", MAX_TRACKS_LIMIT)):
            if getattr(self, name) > limit:
                raise ValueError(
                    f"{name} must be at most {limit} (the compiled step's memory grows with its square), "
                    f"got {getattr(self, name)}"
                )
        names = ("min_face_score", "nms_iou", "iou_threshold", "scale", "idnet_link_threshold")
        for name in names if self.scale is not None else [n for n in names if n != "scale"]:
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not math.isfinite(value)
            ):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if self.threshold is not None and (
            isinstance(self.threshold, bool)
            or not isinstance(self.threshold, (int, float))
            or not math.isfinite(self.threshold)
        ):
            raise ValueError(f"threshold must be a finite number or None, got {self.threshold!r}")
        if not 0.0 < self.nms_iou <= 1.0:
            raise ValueError(f"nms_iou must be in (0, 1], got {self.nms_iou}")
        if (
            isinstance(self.min_hits, bool)
            or not isinstance(self.min_hits, int)
            or self.min_hits < 0
        ):
            raise ValueError(
                f"min_hits must be an integer >= 0 (0 reports tracks from birth), got {self.min_hits!r}"
            )
        if isinstance(self.max_age, bool) or not isinstance(self.max_age, int) or self.max_age < 0:
            raise ValueError(f"max_age must be an integer >= 0, got {self.max_age!r}")
        if not 0.0 <= self.min_face_score <= 1.0:
            raise ValueError(f"min_face_score must be in [0, 1], got {self.min_face_score}")
        if not 0.0 < self.iou_threshold < 1.0:
            raise ValueError(f"iou_threshold must be in (0, 1), got {self.iou_threshold}")
        if self.threshold is not None and not -1.0 <= self.threshold <= 1.0:
            raise ValueError(
                f"threshold must be a cosine similarity in [-1, 1], got {self.threshold}"
            )
        if not -1.0 <= self.idnet_link_threshold <= 1.0:
            raise ValueError(
                f"idnet_link_threshold must be in [-1, 1], got {self.idnet_link_threshold}"
            )
        if not isinstance(self.idnet_memory_frames, int) or self.idnet_memory_frames < 0:
            raise ValueError(
                f"idnet_memory_frames must be an integer >= 0, got {self.idnet_memory_frames!r}"
            )
        if self.scale is not None and not 0.05 <= self.scale <= 4.0:
            raise ValueError(f"scale must be in [0.05, 4] or None (automatic), got {self.scale}")
        if self.backend not in ("jax", "onnxruntime"):
            raise ValueError(f"backend must be 'jax' or 'onnxruntime', got {self.backend!r}")

    def sort_config(self) -> tracking.SortConfig:
        return tracking.SortConfig(
            max_age=self.max_age,
            min_hits=self.min_hits,
            iou_threshold=self.iou_threshold,
            max_tracks=self.max_tracks,
            max_detections=self.max_faces,
        )

    def detector_config(self) -> DetectorConfig:
        return DetectorConfig(
            min_score=self.min_face_score,
            nms_iou=self.nms_iou,
            pre_nms_topk=max(256, 4 * self.max_faces),
            max_faces=self.max_faces,
        )


class StepOutputs(NamedTuple):
    detections: FaceDetections  # (C, K, ...)
    tracks: tracking.TrackOutputs  # (C, T)


@cached_jit(static_argnames=("model_config", "sort_config", "pre_nms_topk", "max_faces"))
def detect_track_step(
    det_params,
    frames_uint8,
    image_hw,
    camera_valid,
    min_score,
    nms_iou,
    sort_state,
    *,
    model_config,
    sort_config,
    pre_nms_topk,
    max_faces,
):
    """One frame of every camera: detect faces, then advance every camera's tracker (pure).

    Args:
        frames_uint8: (C, H, W, 3) uint8 BGR canvases; image_hw (C, 2) real sizes; camera_valid (C,) bool (a camera
            that has ended or whose frame was unreadable gets no detections this step).
    """
    det = detect_faces(
        det_params,
        frames_uint8,
        image_hw,
        min_score,
        nms_iou,
        model_config=model_config,
        pre_nms_topk=pre_nms_topk,
        max_faces=max_faces,
    )
    det = det._replace(valid=det.valid & camera_valid[:, None])
    stepped, tracks = tracking.step(sort_config, sort_state, det.boxes, det.scores, det.valid)
    # a camera without a frame keeps its tracker as if it ran alone (the step is skipped there)
    return tracking.hold_streams(stepped, sort_state, camera_valid), StepOutputs(det, tracks)


@cached_jit(static_argnames=("sort_config",))
def predict_track_step(sort_state, camera_valid, *, sort_config):
    """Kalman prediction of every camera with a frame (``detect_every > 1``); the others keep their state."""
    stepped, tracks = tracking.predict_step(sort_config, sort_state)
    return tracking.hold_streams(stepped, sort_state, camera_valid), tracks


@cached_jit(
    static_argnames=("canvas_hw", "model_config", "sort_config", "pre_nms_topk", "max_faces"),
)
def heads_track_step(
    loc,
    conf,
    landms,
    image_hw,
    camera_valid,
    min_score,
    nms_iou,
    sort_state,
    *,
    canvas_hw,
    model_config,
    sort_config,
    pre_nms_topk,
    max_faces,
):
    """:func:`detect_track_step` after the network: raw heads (the onnxruntime backend's) -> decoding, top-k, NMS
    (``jaxface.detector.detections_from_heads``) -> SORT step of every camera (pure)."""
    det = detections_from_heads(
        loc,
        conf,
        landms,
        image_hw,
        min_score,
        nms_iou,
        canvas_hw=canvas_hw,
        model_config=model_config,
        pre_nms_topk=pre_nms_topk,
        max_faces=max_faces,
    )
    det = det._replace(valid=det.valid & camera_valid[:, None])
    stepped, tracks = tracking.step(sort_config, sort_state, det.boxes, det.scores, det.valid)
    # a camera without a frame keeps its tracker as if it ran alone (the step is skipped there)
    return tracking.hold_streams(stepped, sort_state, camera_valid), StepOutputs(det, tracks)


@cached_jit(static_argnames=("crop_hw",))
def _align_gathered(frames_uint8, cams, landmarks5, valid, *, crop_hw):
    """The aligned crops (N, 1, h, w, 3) float32 and their mask (N, 1) of N faces, each from its camera's frame
    (embed_faces' alignment; the onnxruntime backend embeds them)."""
    crops, _, ok = align_faces(
        frames_uint8[cams], landmarks5, valid, crop_hw=crop_hw, template=template_for(crop_hw)
    )
    return crops, ok


@cached_jit(static_argnames=("config", "chunk_size"))
def _embed_gathered(rec_params, frames_uint8, cams, landmarks5, valid, *, config, chunk_size):
    """Align and embed N faces, each from its own camera's frame (frames gathered on the device)."""
    return embed_faces(
        rec_params,
        frames_uint8[cams],
        landmarks5,
        valid,
        config=config,
        chunk_size=chunk_size,
        compute_prefix=True,  # the wanted faces come first: the padding of the bucket costs nothing
    )


@dataclass
class TrackEvidence:
    votes: dict = field(default_factory=lambda: defaultdict(float))  # name -> summed similarity
    counts: dict = field(default_factory=lambda: defaultdict(int))  # name -> recognitions
    recognitions: int = 0
    last_similarity: float = -1.0
    appearance: np.ndarray | None = None  # summed identity-network embeddings (option)
    linked: tuple[str, float] | None = (
        None  # name inherited from a lost track by appearance (option)
    )


class TrackIdentities:
    """Identity evidence per (camera, track id): the similarity of every confident recognition is summed per name,
    and the track's name is the one with the largest sum, so one bad frame cannot flip it; recognitions below the
    gallery threshold count as seen but add no vote, and a track with no vote is 'unknown'."""

    def __init__(self, link_threshold: float = 0.9, memory_frames: int = 125):
        self.tracks: dict[tuple[int, int], TrackEvidence] = {}
        self.link_threshold = link_threshold
        self.memory_frames = memory_frames
        self.lost: dict[int, list] = defaultdict(
            list
        )  # camera -> [(name, unit appearance, step lost)]
        self.step = 0

    def add_appearance(self, camera: int, track_id: int, embedding: np.ndarray) -> None:
        """Accumulate an identity-network embedding; an unnamed track is linked to the most similar recently lost
        named track of its camera when the cosine similarity reaches ``link_threshold``."""
        ev = self.tracks.setdefault((camera, track_id), TrackEvidence())
        ev.appearance = (
            embedding.astype(np.float64) if ev.appearance is None else ev.appearance + embedding
        )
        if ev.votes or not self.lost.get(camera):
            return
        unit = ev.appearance / max(np.linalg.norm(ev.appearance), 1e-12)
        best = max(
            ((float(unit @ emb), name) for name, emb, _ in self.lost[camera]), default=(-1.0, "")
        )
        ev.linked = (best[1], best[0]) if best[0] >= self.link_threshold else None

    def add(self, camera: int, track_id: int, name: str, similarity: float, known: bool) -> None:
        ev = self.tracks.setdefault((camera, track_id), TrackEvidence())
        ev.recognitions += 1
        ev.last_similarity = float(similarity)
        if known:
            ev.votes[name] += float(similarity)
            ev.counts[name] += 1

    def identity(self, camera: int, track_id: int) -> tuple[str, float]:
        """(name, mean similarity of its votes) or ('unknown', last similarity)."""
        ev = self.tracks.get((camera, track_id))
        if ev is None:
            return UNKNOWN, -1.0
        if not ev.votes:
            if ev.linked is not None:
                return ev.linked
            return UNKNOWN, ev.last_similarity
        name = max(ev.votes, key=ev.votes.get)
        return name, ev.votes[name] / ev.counts[name]

    def has(self, camera: int, track_id: int) -> bool:
        return (camera, track_id) in self.tracks

    def is_known(self, camera: int, track_id: int) -> bool:
        ev = self.tracks.get((camera, track_id))
        return bool(ev and ev.votes)

    def forget_dead(self, camera: int, alive_ids: set[int]) -> None:
        """Drop the evidence of tracks that no longer exist (keeps memory flat over long footage)."""
        for key in [k for k in self.tracks if k[0] == camera and k[1] not in alive_ids]:
            ev = self.tracks.pop(key)
            if ev.appearance is not None and ev.votes and self.memory_frames > 0:
                name = max(ev.votes, key=ev.votes.get)
                unit = ev.appearance / max(np.linalg.norm(ev.appearance), 1e-12)
                self.lost[camera].append((name, unit, self.step))
        if camera in self.lost:
            self.lost[camera] = [
                x for x in self.lost[camera] if self.step - x[2] <= self.memory_frames
            ]

    def to_json(self) -> dict:
        tracks = {
            f"{c}:{t}": {
                "votes": dict(e.votes),
                "counts": dict(e.counts),
                "recognitions": e.recognitions,
                "last_similarity": e.last_similarity,
                "linked": e.linked,
                "appearance": None if e.appearance is None else e.appearance.tolist(),
            }
            for (c, t), e in self.tracks.items()
        }
        lost = {str(c): [[n, emb.tolist(), s] for n, emb, s in v] for c, v in self.lost.items()}
        return {
            "tracks": tracks,
            "lost": lost,
            "step": self.step,
            "link_threshold": self.link_threshold,
            "memory_frames": self.memory_frames,
        }

    @classmethod
    def from_json(cls, data: dict) -> "TrackIdentities":
        out = cls(data["link_threshold"], data["memory_frames"])
        out.step = data["step"]
        for key, e in data["tracks"].items():
            c, t = (int(v) for v in key.split(":"))
            ev = TrackEvidence(recognitions=e["recognitions"], last_similarity=e["last_similarity"])
            ev.votes.update(e["votes"])
            ev.counts.update(e["counts"])
            ev.linked = tuple(e["linked"]) if e.get("linked") else None
            ev.appearance = None if e.get("appearance") is None else np.asarray(e["appearance"])
            out.tracks[(c, t)] = ev
        for c, items in data["lost"].items():
            out.lost[int(c)] = [(n, np.asarray(emb), s) for n, emb, s in items]
        return out


class FacePipeline:
    """Detector, recogniser, gallery and tracker, loaded once and compiled once for a camera layout.

    >>> pipe = FacePipeline(gallery="people.db")                      # doctest: +SKIP
    >>> rows = pipe.process([frames_cam0, frames_cam1])                # doctest: +SKIP
    >>> pipe.run(["cam0.mp4", "cam1/"], "out/")                        # doctest: +SKIP
    """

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
        params = self.recognizer.params
        device = self._embedding_device()
        if device is not None:  # a device of its own: runs while the next step's detection runs
            params, frames_device = (
                self._recognizer_params_on(device),
                jax.device_put(frames_device, device),
            )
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
        of a step overlaps the next step's detection (jaxface.runner dispatches that first)."""
        if not getattr(self, "embed_apart", True):
            return None
        devices = jax.local_devices()
        return devices[-1] if len(devices) > 1 else None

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
        sink's :meth:`~jaxface.runner.Sink.add_recognitions` (the track store's); with it, faces are embedded even
        without a gallery."""
        hook = on_recognition
        if not detector_ran or (self.gallery is None and hook is None):
            return 0
        full = step_index % self.config.recognize_every == 0
        num_cams = tracks.ids.shape[0]
        wanted: list[list[tuple[int, int]]] = [
            [] for _ in range(num_cams)
        ]  # per camera (slot, det index)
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
        flat = [(c, slot, d) for c, items in enumerate(wanted) for slot, d in items]
        if not flat:
            return 0
        # one crop per wanted face, padded to a bucket: cost follows the faces, not cameras x widest camera
        width = bucket_size(len(flat), EMBED_BUCKETS)
        cams = np.zeros((width,), np.int32)
        lmk = np.zeros((width, 1, 5, 2), np.float32)
        valid = np.zeros((width, 1), bool)
        for j, (c, _, d) in enumerate(flat[:width]):
            cams[j], lmk[j, 0], valid[j, 0] = c, detections.landmarks[c, d], True
        t0 = time.perf_counter()
        emb = self._embed_gathered(frames_device, cams, lmk, valid)[:, 0]
        self.timings["embed_s"] += time.perf_counter() - t0
        if hook is not None:
            hook(
                step_index,
                [(c, int(tracks.ids[c, slot]), d) for c, slot, d in flat],
                emb[: len(flat)],
                detections,
            )
        if self.gallery is None:  # embedded for the store only: seen, no name
            for c, slot, _ in flat:
                identities.add(c, int(tracks.ids[c, slot]), UNKNOWN, -1.0, False)
            return len(flat)
        result = self.gallery.match(emb[: len(flat)], self.threshold)
        for (c, slot, _), name, sim, known in zip(
            flat, result.names, result.similarity, result.known
        ):
            identities.add(c, int(tracks.ids[c, slot]), name, float(sim), bool(known))
        if self.idnet is not None:
            self._add_appearance(
                frames_device,
                wanted,
                bucket_size(max(len(w) for w in wanted), EMBED_BUCKETS),
                detections,
                tracks,
                identities,
            )
        return len(flat)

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
        ``on_tentative(step, rows per camera)``: the sink's :meth:`~jaxface.runner.Sink.add_tentative`, given the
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

    def run(self, inputs: list, out_dir: str | Path, **kwargs):
        """Run the job on files and write the outputs (see :func:`jaxface.run.run_to_directory`)."""
        # the public facade composes the two passes one layer up (the one upward import: .importlinter)
        from jaxface.run import run_to_directory

        return run_to_directory(self, inputs, out_dir, **kwargs)

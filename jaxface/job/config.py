"""The job's settings: :class:`PipelineConfig` (validated here, never inside jit) and its bounds."""

import math
from dataclasses import dataclass

import tracking
from jaxface.detector import (
    DetectorConfig,
)

UNKNOWN = "unknown"
# the job's face-count buckets: the network runs only the chunks holding faces (embed_faces compute_prefix), so few
# buckets cost little compute and save a trace + compile (or cache load) per bucket in every process
EMBED_BUCKETS = (8, 32, 128)
# the default mode's embedding batch (jaxface.job.embedding_queue): faces of many steps embedded together, always in
# batches of this many rows (the network runs only the chunks holding faces), so the network runs at its batched
# speed and a face's embedding never depends on its companions
EMBED_BATCH = 128
# ... or once this many steps wait for their embeddings (rows reach the disk at most this many steps late, and
# footage with few faces holds little)
EMBED_HOLD_STEPS = 64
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
    # own scale, chosen by the job from the faces of its first frames (jaxface.job.cameras.choose_scale, docs/speed.md)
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

"""Face quality for recognition (pure NumPy): detection score x size term x frontalness, in [0, 1].

Owns :func:`face_quality` and its terms: :func:`size_term` (the face's side in pixels), :func:`pose_frontalness5`
(from the five points' head pose, the default) and :func:`frontalness` (the nose-offset measure before), and the
choice between the two (FRONTALNESS, FRONTALNESS_METHODS). The job stores each recognition's quality in the track
store (:mod:`jaxface.trackstore`); the batch pass weights votes and recomputes old stores' qualities with it
(:mod:`jaxface.batch`). docs/batch.md and docs/pose.md describe the measures.
"""

import numpy as np

from jaxface.pose import pose_from_5_batch, pose_frontalness

# How face_quality measures frontalness: 'pose' (default) from the five points' head pose (jaxface.pose.pose_from_5,
# jaxface.pose.pose_frontalness: 1 up to 30 degrees of yaw and pitch, 0 from 75); 'offset' the nose's offset from
# the eyes' bisector (:func:`frontalness`, the measure before; it calls three-quarter faces profiles: docs/batch.md)
FRONTALNESS = "pose"
FRONTALNESS_METHODS = ("pose", "offset")


def frontalness(landmarks5) -> np.ndarray:
    """The nose-offset frontalness (``face_quality(..., method='offset')``), from the five points (eyes, nose, mouth
    corners): 1 when the nose lies on the perpendicular bisector of the eyes, falling linearly to 0 when it reaches
    an eye (a profile). Roll-invariant. A three-quarter face (yaw about 45 degrees) already scores near 0.1-0.3.

    landmarks5: (..., 5, 2) -> (...,) in [0, 1].
    """
    lm = np.asarray(landmarks5, np.float64)
    left, right, nose = lm[..., 0, :], lm[..., 1, :], lm[..., 2, :]
    axis = right - left
    dist = np.linalg.norm(axis, axis=-1)
    unit = axis / np.maximum(dist, 1e-9)[..., None]
    offset = np.sum((nose - (left + right) / 2) * unit, axis=-1) / np.maximum(dist / 2, 1e-9)
    return np.clip(1.0 - np.abs(offset), 0.0, 1.0)


def size_term(face_px) -> np.ndarray:
    """0 for faces of 12 px or less (side of the box, in the pixels the recogniser saw), 1 from 64 px up, linear
    between: MobileFaceNet works on 112 px crops, and faces under about 20 px are rarely recognised."""
    return np.clip((np.asarray(face_px, np.float64) - 12.0) / (64.0 - 12.0), 0.0, 1.0)


def pose_frontalness5(landmarks5) -> np.ndarray:
    """Frontalness from the head pose of the five points: (..., 5, 2) -> (...,) in [0, 1]
    (:func:`jaxface.pose.pose_frontalness` of :func:`jaxface.pose.pose_from_5_batch`, the NumPy form of
    ``pose_from_5``; 0 where the pose is unknown)."""

    return pose_frontalness(pose_from_5_batch(landmarks5))


def face_quality(det_score, face_px, landmarks5, method: str = FRONTALNESS) -> np.ndarray:
    """Quality of a face for recognition in [0, 1]: detection score x size term x frontalness (``method`` one of
    FRONTALNESS_METHODS: 'pose', :func:`pose_frontalness5`, or 'offset', :func:`frontalness`)."""
    if method not in FRONTALNESS_METHODS:
        raise ValueError(f"frontalness method must be one of {FRONTALNESS_METHODS}, got {method!r}")
    front = pose_frontalness5(landmarks5) if method == "pose" else frontalness(landmarks5)
    return np.clip(np.asarray(det_score, np.float64), 0, 1) * size_term(face_px) * front

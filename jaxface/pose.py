"""Head pose (pitch, yaw, roll in degrees) from 2-D face landmarks, by ``cv2.solvePnP`` against a generic 3-D face.

Two point sets, both in image pixels, "left" meaning the image's left:

* the 17 points of abyssss52's PFLD (:data:`jaxface.landmarks.WFLW17`, ``LandmarkDetector(name="pfld17")``):
  :func:`pose_from_17`;
* RetinaFace's five (eye centres, nose tip, mouth corners): :func:`pose_from_5`.

The 3-D reference (:data:`MODEL17_MM`, millimetres; :data:`MODEL5_MM` is its five-point subset) was written for this
project from published adult averages: horizontal widths and vertical heights from Farkas, *Anthropometry of the Head
and Face* (2nd ed., 1994; North American adults, the mean of the male and female means, rounded): biocular width ex-ex
89, intercanthal en-en 32, nose width al-al 33 (the nostril bottoms WFLW 55/59 sit inside it, +-15), mouth width ch-ch
52, nasal height n-sn 53, upper lip sn-sto 21, lower vermilion 10, face height n-gn 117; interpupillary distance 62
(Dodgson 2004, "Variation and extrema of human interpupillary distance", adult means 63.4 / 61.7). Depths are rougher
(relative to the corneal apex, positive into the head): lateral canthus 12 behind it (Hertel exophthalmometry puts
the corneal apex about 16 in front of the lateral orbital rim), medial canthus 6, nasal tip 30 in front (tip
projection about 0.6 x the nasal length of about 47, Goode's ratio, from an alar base about 5 in front), lips 15
in front, mouth corners 3, chin 8, inner brow 8 in front and outer brow 5 behind. Pose from landmarks depends on the
nose's protrusion relative to the eye and mouth lines far more than on these millimetres.

Conventions. Model axes: x to the image's right, y down, z away from the camera (into the head), so a face looking
straight into the camera has rotation I. The rotation is ``R = Rz(roll) @ Ry(yaw) @ Rx(pitch)``: **yaw > 0** turns the
face towards the image's left (its nose tip moves left), **pitch > 0** tilts it down, **roll > 0** turns it clockwise
in the image. Roll is the outermost factor, so an in-plane rotation of the points about their centroid changes only
roll. The camera: principal point at the points' centroid, focal length :data:`FOCAL_FACTOR` x the points' RMS spread
(25 x the spread is about 10 face heights away, 1-2 m: nearly orthographic, as faces in video frames are), which
makes the result independent of where the face is in the frame and of its size.

Pure numpy / OpenCV functions of their arguments (host side; solvePnP has no XLA form): about 0.1 ms per face
(0.3-2.5 ms on the loaded 2-core machine). :func:`pose_frontalness` turns a pose into the face quality's frontalness
term (jaxface.quality.frontalness) and :data:`VOTE_MAX_YAW_DEG` is the batch pass's vote gate (docs/pose.md).
"""

import math

import numpy as np

# columns: x (image right), y (down), z (into the head), mm; rows in the order of jaxface.landmarks.WFLW17
MODEL17_MM = np.array(
    [
        [-48.0, -19.0, 5.0],  # 33 left brow, outer end
        [-18.0, -21.0, -8.0],  # 37 left brow, inner end
        [18.0, -21.0, -8.0],  # 42 right brow, inner end
        [48.0, -19.0, 5.0],  # 46 right brow, outer end
        [-44.5, 0.0, 12.0],  # 60 left eye, outer corner (exocanthion)
        [-16.0, 0.0, 6.0],  # 64 left eye, inner corner (endocanthion)
        [16.0, 0.0, 6.0],  # 68 right eye, inner corner
        [44.5, 0.0, 12.0],  # 72 right eye, outer corner
        [-15.0, 41.0, -10.0],  # 55 left nostril bottom
        [15.0, 41.0, -10.0],  # 59 right nostril bottom
        [-26.0, 64.0, -3.0],  # 76 left mouth corner (cheilion)
        [26.0, 64.0, -3.0],  # 82 right mouth corner
        [0.0, 75.0, -15.0],  # 85 lower lip, middle
        [0.0, 108.0, -8.0],  # 16 chin (gnathion)
        [0.0, 32.0, -30.0],  # 54 nose tip (pronasale)
        [-31.0, 0.0, 0.0],  # 96 left eye centre (pupil)
        [31.0, 0.0, 0.0],  # 97 right eye centre
    ]
)
FIVE_OF_17 = (
    15,
    16,
    14,
    10,
    11,
)  # RetinaFace order: left eye, right eye, nose tip, left/right mouth corner
MODEL5_MM = MODEL17_MM[list(FIVE_OF_17)]
# the same points with the image's left and right exchanged (mirror symmetry of the model and the tests)
MIRROR17 = (3, 2, 1, 0, 7, 6, 5, 4, 9, 8, 11, 10, 12, 13, 14, 16, 15)
MIRROR5 = (1, 0, 2, 4, 3)
FOCAL_FACTOR = 25.0


def rotation_from_euler(pitch: float, yaw: float, roll: float) -> np.ndarray:
    """Degrees -> (3, 3) ``Rz(roll) @ Ry(yaw) @ Rx(pitch)``."""
    p, y, r = (math.radians(v) for v in (pitch, yaw, roll))
    rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    ry = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
    rz = np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]])
    return rz @ ry @ rx


def euler_from_rotation(rotation) -> np.ndarray:
    """(3, 3) rotation -> (3,) pitch, yaw, roll in degrees (inverse of :func:`rotation_from_euler`, yaw in
    [-90, 90])."""
    m = np.asarray(rotation, np.float64)
    yaw = math.asin(float(np.clip(-m[2, 0], -1.0, 1.0)))
    pitch = math.atan2(m[2, 1], m[2, 2])
    roll = math.atan2(m[1, 0], m[0, 0])
    return np.degrees([pitch, yaw, roll])


def project(model_mm, angles, distance_mm: float = 1000.0, focal_px: float = 1000.0, centre=(0, 0)):
    """Pinhole projection of the model rotated by ``angles`` (pitch, yaw, roll degrees) at ``distance_mm`` in front
    of a camera with focal length ``focal_px`` and principal point ``centre`` -> (K, 2) pixels (for tests and
    synthetic checks)."""
    pts = np.asarray(model_mm, np.float64) @ rotation_from_euler(*angles).T
    pts[:, 2] += distance_mm
    return focal_px * pts[:, :2] / pts[:, 2:3] + np.asarray(centre, np.float64)


def _solve_one(points, model, focal_factor: float) -> np.ndarray:
    import cv2

    pts = np.asarray(points, np.float64)
    if pts.shape != (len(model), 2) or not np.all(np.isfinite(pts)):
        return np.full(3, np.nan)
    centre = pts.mean(axis=0)
    spread = float(np.sqrt(np.mean(np.sum((pts - centre) ** 2, axis=1))))
    if spread < 1e-3:
        return np.full(3, np.nan)
    # the model's x-y centroid at its origin, so that the origin projects near the principal point (the points'
    # centroid): otherwise the offset reads as a viewing angle (degrees of pitch at close range)
    model = model - np.array([*model[:, :2].mean(axis=0), 0.0])
    model_spread = float(np.sqrt(np.mean(np.sum(model[:, :2] ** 2, axis=1))))
    focal = focal_factor * spread
    camera = np.array([[focal, 0, centre[0]], [0, focal, centre[1]], [0, 0, 1]], np.float64)
    # start from a frontal face at the distance its size says, so that the solver stays on the visible side, turned
    # in the image plane as a 2-D Procrustes fit of the model's x-y to the points says (any roll, even upside down)
    d, m = pts - centre, model[:, :2]
    roll0 = math.atan2(
        float(np.sum(m[:, 0] * d[:, 1] - m[:, 1] * d[:, 0])),
        float(np.sum(m[:, 0] * d[:, 0] + m[:, 1] * d[:, 1])),
    )
    rvec = np.array([[0.0], [0.0], [roll0]])
    tvec = np.array([[0.0], [0.0], [focal_factor * model_spread]])
    ok, rvec, tvec = cv2.solvePnP(
        model.astype(np.float64),
        np.ascontiguousarray(pts.reshape(-1, 1, 2)),
        camera,
        None,
        rvec,
        tvec,
        useExtrinsicGuess=True,
        flags=cv2.SOLVEPNP_ITERATIVE,
    )
    if not ok or float(tvec[2, 0]) <= 0:
        return np.full(3, np.nan)
    rotation, _ = cv2.Rodrigues(rvec)
    return euler_from_rotation(rotation)


def head_pose(points, model_mm, focal_factor: float = FOCAL_FACTOR) -> np.ndarray:
    """(..., K, 2) image points of the model's K landmarks -> (..., 3) pitch, yaw, roll in degrees (NaN for a
    face with non-finite or coincident points, or where the solver fails)."""
    model = np.asarray(model_mm, np.float64)
    pts = np.asarray(points, np.float64)
    if pts.ndim < 2 or pts.shape[-2:] != (len(model), 2):
        raise ValueError(f"points must be (..., {len(model)}, 2), got {pts.shape}")
    flat = pts.reshape(-1, len(model), 2)
    out = (
        np.stack([_solve_one(p, model, focal_factor) for p in flat])
        if len(flat)
        else np.zeros((0, 3))
    )
    return out.reshape(*pts.shape[:-2], 3)


def pose_from_17(landmarks17) -> np.ndarray:
    """(..., 17, 2) abyssss52 PFLD points (image pixels) -> (..., 3) pitch, yaw, roll degrees."""
    return head_pose(landmarks17, MODEL17_MM)


def pose_from_5(landmarks5) -> np.ndarray:
    """(..., 5, 2) RetinaFace points (image pixels) -> (..., 3) pitch, yaw, roll degrees."""
    return head_pose(landmarks5, MODEL5_MM)


def pose_quality(angles, yaw_sigma: float = 25.0, pitch_sigma: float = 20.0) -> np.ndarray:
    """(..., 3) pitch, yaw, roll degrees -> (...) frontal-pose score in [0, 1] (the Gaussian of
    :func:`jaxface.landmarks.frontal_quality`, same sigmas); 0 where the pose is unknown (NaN)."""
    a = np.asarray(angles, np.float64)
    q = np.exp(-0.5 * ((a[..., 1] / yaw_sigma) ** 2 + (a[..., 0] / pitch_sigma) ** 2))
    return np.where(np.isfinite(q), q, 0.0)


# Frontalness of a face for recognition from its pose: 1 up to FRONTAL_UP_TO_DEG of |yaw| (and of |pitch|), 0 from
# PROFILE_FROM_DEG on, a raised cosine between. The boundaries are the face recognition literature's, not tuned on
# this project's footage: Multi-PIE (Gross et al. 2010) films every session from 15-degree yaw steps and its
# cameras up to +-30 degrees are the ones commonly pooled as near-frontal; from +-75 degrees the far eye is behind
# the nose bridge, the views CFP (Sengupta et al. 2016) collects as "profile" against its frontal set. RetinaFace's
# five points saturate there too: a nose tip beyond the near eye reads as about 70 degrees (docs/pose.md).
FRONTAL_UP_TO_DEG = 30.0
PROFILE_FROM_DEG = 75.0
# A face turned further casts no name vote in the batch pass (jaxface.batch.decide_name): 60 degrees, between the
# half-profile views (Multi-PIE's +-45) and profile (75, above); 45 silenced genuine three-quarter faces, whose
# five-point yaw reads 47-69 (docs/batch.md)
VOTE_MAX_YAW_DEG = 60.0


def angle_weight(
    degrees, frontal_up_to: float = FRONTAL_UP_TO_DEG, profile_from: float = PROFILE_FROM_DEG
):
    """|angle| in degrees -> weight in [0, 1]: 1 up to ``frontal_up_to``, 0 from ``profile_from``, raised cosine
    between (0.5 halfway); 0 where the angle is unknown (NaN)."""
    a = np.abs(np.asarray(degrees, np.float64))
    t = np.clip((a - frontal_up_to) / (profile_from - frontal_up_to), 0.0, 1.0)
    w = 0.5 * (1.0 + np.cos(np.pi * t))
    return np.where(np.isfinite(w), w, 0.0)


def pose_frontalness(angles) -> np.ndarray:
    """(..., 3) pitch, yaw, roll degrees -> (...) frontalness in [0, 1]: ``angle_weight(yaw) x angle_weight(pitch)``
    (roll is undone by the alignment, so it costs nothing); 0 where the pose is unknown."""
    a = np.asarray(angles, np.float64)
    return angle_weight(a[..., 1]) * angle_weight(a[..., 0])


# ---- vectorised pose (NumPy only) -----------------------------------------------------------------------------------
def _rodrigues(rvec) -> np.ndarray:
    """(N, 3) rotation vectors -> (N, 3, 3) matrices."""
    return np.stack(_rotation_entries(rvec), axis=1).reshape(-1, 3, 3)


def _rotation_entries(rvec):
    """(N, 3) rotation vectors -> the nine (N,) entries of their matrices, row-major (Rodrigues' formula)."""
    theta = np.linalg.norm(rvec, axis=-1)
    inv = 1.0 / np.where(theta < 1e-12, 1.0, theta)
    x, y, z = rvec[:, 0] * inv, rvec[:, 1] * inv, rvec[:, 2] * inv
    s, c = np.sin(theta), 1.0 - np.cos(theta)
    return (
        1 + c * (x * x - 1),
        c * x * y - s * z,
        c * x * z + s * y,
        c * x * y + s * z,
        1 + c * (y * y - 1),
        c * y * z - s * x,
        c * x * z - s * y,
        c * y * z + s * x,
        1 + c * (z * z - 1),
    )


def _project_batch(params, model, focal, centre) -> np.ndarray:
    """(N, 6) rotation vector + translation -> (N, 2K) pixels (x of every point, then y)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = (
        e[:, None] for e in _rotation_entries(params[:, :3])
    )
    mx, my, mz = model[:, 0], model[:, 1], model[:, 2]
    px = r00 * mx + r01 * my + r02 * mz + params[:, 3:4]
    py = r10 * mx + r11 * my + r12 * mz + params[:, 4:5]
    pz = r20 * mx + r21 * my + r22 * mz + params[:, 5:6]
    pz = np.where(np.abs(pz) < 1e-9, 1e-9, pz)
    f = focal[:, None] / pz
    return np.concatenate([f * px + centre[:, :1], f * py + centre[:, 1:]], axis=1)


_CHUNK = 32768  # faces per vectorised solve


def head_pose_batch(
    points, model_mm, focal_factor: float = FOCAL_FACTOR, iterations: int = 30
) -> np.ndarray:
    """:func:`head_pose` for many faces at once in NumPy only (no per-face solver call): the same camera, start
    and reprojection error, minimised by Levenberg-Marquardt steps taken for all faces together (forward-difference
    Jacobians). Agrees with ``cv2.solvePnP`` to a small fraction of a degree on real faces (tests/components/test_face_quality.py;
    experiments/eval_face_quality.py, in git at 169ccd5) at a fraction of its cost per face. (..., K, 2) -> (..., 3)
    degrees, NaN where :func:`head_pose` gives NaN."""
    model = np.asarray(model_mm, np.float64)
    pts = np.asarray(points, np.float64)
    if pts.ndim < 2 or pts.shape[-2:] != (len(model), 2):
        raise ValueError(f"points must be (..., {len(model)}, 2), got {pts.shape}")
    flat = pts.reshape(-1, len(model), 2)
    n = len(flat)
    if n > _CHUNK:  # bounded memory on a long run's store (the Jacobians are 60 floats per face)
        parts = [
            head_pose_batch(flat[i : i + _CHUNK], model, focal_factor, iterations)
            for i in range(0, n, _CHUNK)
        ]
        return np.concatenate(parts).reshape(*pts.shape[:-2], 3)
    out = np.full((n, 3), np.nan)
    if n == 0:
        return out.reshape(*pts.shape[:-2], 3)
    finite = np.all(np.isfinite(flat), axis=(1, 2))
    safe = np.where(finite[:, None, None], flat, 0.0)
    centre = safe.mean(axis=1)
    spread = np.sqrt(np.mean(np.sum((safe - centre[:, None]) ** 2, axis=2), axis=1))
    ok = finite & (spread >= 1e-3)
    if not ok.any():
        return out.reshape(*pts.shape[:-2], 3)
    obs, centre, spread = safe[ok], centre[ok], spread[ok]
    model = model - np.array([*model[:, :2].mean(axis=0), 0.0])
    model_spread = float(np.sqrt(np.mean(np.sum(model[:, :2] ** 2, axis=1))))
    focal = focal_factor * spread
    d, m = obs - centre[:, None], model[None, :, :2]
    roll0 = np.arctan2(
        np.sum(m[..., 0] * d[..., 1] - m[..., 1] * d[..., 0], axis=1),
        np.sum(m[..., 0] * d[..., 0] + m[..., 1] * d[..., 1], axis=1),
    )
    params = np.zeros((len(obs), 6))
    params[:, 2], params[:, 5] = roll0, focal_factor * model_spread
    # steps in units that make the problem well scaled: radians for rotation, millimetres for translation
    eps = np.array([1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-2])

    target = np.concatenate([obs[..., 0], obs[..., 1]], axis=1)

    def residual(p, i):
        return _project_batch(p, model, focal[i], centre[i]) - target[i]

    everyone = np.arange(len(obs))
    r = residual(params, everyone)
    cost = np.sum(r**2, axis=1)
    lam = np.full(len(obs), 1e-3)
    act = everyone  # the faces still improving: each step works on those only
    for _ in range(iterations):
        p, ra, la = params[act], r[act], lam[act]
        # the six forward differences in one projection of the six perturbed copies (NumPy's cost per call,
        # not per face, dominates at a step's few faces); the same values as one projection per parameter
        perturbed = p[None] + (eps[:, None] * np.eye(6))[:, None, :]  # (6, n, 6)
        projected = residual(perturbed.reshape(-1, 6), np.tile(act, 6)).reshape(6, len(act), -1)
        jac = np.stack([(projected[i] - ra) / eps[i] for i in range(6)], axis=2)
        jtj = np.swapaxes(jac, 1, 2) @ jac
        g = np.einsum("nki,nk->ni", jac, ra)
        diag = np.einsum("nii->ni", jtj)
        a = jtj + (la[:, None] * (diag + 1e-12))[:, :, None] * np.eye(6)
        try:
            step = -np.linalg.solve(a, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            step = -np.einsum("nij,nj->ni", np.linalg.pinv(a), g)
        trial = p + step
        r_new = residual(trial, act)
        cost_new = np.sum(r_new**2, axis=1)
        before = cost[act]
        better = np.isfinite(cost_new) & (cost_new < before)
        params[act[better]] = trial[better]
        r[act[better]] = r_new[better]
        cost[act[better]] = cost_new[better]
        lam[act] = np.clip(np.where(better, la * 0.3, la * 10.0), 1e-9, 1e9)
        # converged: an accepted step that gained (almost) nothing, or no step small enough to gain anything
        done = (better & (before - cost_new < 1e-6 * (1.0 + before))) | (la >= 1e8)
        act = act[~done]
        if not len(act):
            break
    rot = _rodrigues(params[:, :3])
    yaw = np.arcsin(np.clip(-rot[:, 2, 0], -1.0, 1.0))
    pitch = np.arctan2(rot[:, 2, 1], rot[:, 2, 2])
    roll = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
    angles = np.degrees(np.stack([pitch, yaw, roll], axis=1))
    angles[params[:, 5] <= 0] = np.nan
    out[ok] = angles
    return out.reshape(*pts.shape[:-2], 3)


def pose_from_5_batch(landmarks5) -> np.ndarray:
    """(..., 5, 2) RetinaFace points -> (..., 3) pitch, yaw, roll degrees: :func:`pose_from_5` in NumPy only, for
    many faces at once (the batch pass's yaw gate and quality over a whole store)."""
    return head_pose_batch(landmarks5, MODEL5_MM)

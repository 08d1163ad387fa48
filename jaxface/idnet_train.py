"""Training the identity network: triplet loss with hard-negative mining, augmentation, optax Adam, orbax checkpoints.

As in the thesis: a triplet loss with a margin on squared Euclidean distances between (here L2-normalised) identity
vectors, negatives mined among the most violating ones (one picked at random among the worst three), Adam, random
rotations within 15 degrees and scalings within 30 %. Unlike the thesis, training is batched: each step takes
``ids_per_batch x samples_per_id`` windows cut around one labelled person each, forms every anchor-positive pair in the
batch and mines its negative in the same batch.

Data (:class:`TrackData`): frames plus one row per annotated box (frame, box, identity or -1 for people that only
appear in the person mask, optional landmarks). ``python -m experiments.train_idnet`` builds it from MOT17-13 and the
YouTube Faces clips and, with ``--dataset-out FILE``, writes it as an ``.npz`` for ``python -m jaxface.idnet_train
--dataset FILE --out DIR``.

Checkpoints: ``DIR/ckpt/<step>`` (orbax ``CheckpointManager``: params, Adam state, step, PRNG key); a run started again
with the same ``--out`` resumes from the latest one. The params are also exported for inference to ``DIR/idnet``
(:func:`jaxface.models.idnet.save_idnet`; load them with :func:`jaxface.models.idnet.load_idnet`).
"""

import argparse
import dataclasses
import functools
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxface.models.idnet import IdNetConfig, embed_boxes, init_idnet, save_idnet

# ----------------------------------------------------------------------------------------------------------------------
# Loss and mining (pure, jittable)


def pairwise_sq_dists(embeddings: Float[Array, "n d"]) -> Float[Array, "n n"]:
    """Squared Euclidean distances between all rows (by explicit differences: exact, and 0 on the diagonal)."""
    diff = embeddings[:, None, :] - embeddings[None, :, :]
    return jnp.sum(diff * diff, axis=-1)


def hardest_negatives(
    dists: Float[Array, "n n"], labels: Int[Array, " n"], valid: Bool[Array, " n"], num_hardest: int
) -> tuple[Int[Array, "n h"], Bool[Array, "n h"]]:
    """For each anchor, the ``num_hardest`` closest samples of another identity (the most violating negatives for
    every positive of that anchor, since the violation ``d_ap - d_an + margin`` only depends on the negative
    through ``-d_an``).

    Returns:
        ``(index (N, h), ok (N, h))``: candidate indices sorted closest first, and which of them are real negatives
        (an anchor with fewer than ``h`` negatives has ``ok`` False on the rest).
    """
    n = dists.shape[0]
    h = min(int(num_hardest), n)
    neg = valid[:, None] & valid[None, :] & (labels[:, None] != labels[None, :])
    score = jnp.where(neg, -dists, -jnp.inf)
    top, index = jax.lax.top_k(score, h)
    return index, jnp.isfinite(top)


def mine_negatives(
    dists: Float[Array, "n n"],
    labels: Int[Array, " n"],
    valid: Bool[Array, " n"],
    key: jax.Array,
    num_hardest: int = 3,
) -> tuple[Int[Array, "n n"], Bool[Array, "n n"]]:
    """One negative per anchor-positive pair, drawn uniformly among the anchor's ``num_hardest`` hardest negatives.

    Args:
        dists: (N, N) squared distances (treated as constants).
        labels: (N,) identity labels.
        valid: (N,) which samples exist.
        key: PRNG key; each pair draws independently.
        num_hardest: the thesis picked among the worst 3.

    Returns:
        ``(negative (N, N), pair_ok (N, N))``: ``negative[a, p]`` is the index of the negative for anchor ``a`` and
        positive ``p``; ``pair_ok[a, p]`` is True where ``a != p`` share a label, both are valid and ``a`` has at least
        one negative.
    """
    dists = jax.lax.stop_gradient(dists)
    index, ok = hardest_negatives(dists, labels, valid, num_hardest)
    available = jnp.sum(ok, axis=1)  # (N,)
    n = dists.shape[0]
    u = jax.random.uniform(key, (n, n))
    pick = jnp.minimum(
        jnp.floor(u * available[:, None]).astype(jnp.int32), jnp.maximum(available[:, None] - 1, 0)
    )
    negative = jnp.take_along_axis(index, pick, axis=1)
    eye = jnp.eye(n, dtype=bool)
    pair_ok = (labels[:, None] == labels[None, :]) & valid[:, None] & valid[None, :] & ~eye
    pair_ok = pair_ok & (available[:, None] > 0)
    return negative, pair_ok


def triplet_loss(
    embeddings: Float[Array, "n d"],
    labels: Int[Array, " n"],
    valid: Bool[Array, " n"],
    key: jax.Array,
    *,
    margin: float = 0.2,
    num_hardest: int = 3,
) -> tuple[Float[Array, ""], dict[str, Float[Array, ""]]]:
    """Mean over all anchor-positive pairs of ``max(0, |a - p|^2 - |a - n|^2 + margin)``, ``n`` from
    :func:`mine_negatives`.

    Returns:
        ``(loss, metrics)``; metrics: ``active`` (fraction of triplets with positive loss), ``d_ap`` and ``d_an``
        (mean squared distances), ``pairs`` (number of triplets).
    """
    dists = pairwise_sq_dists(embeddings)
    negative, pair_ok = mine_negatives(dists, labels, valid, key, num_hardest)
    d_ap = dists
    d_an = jnp.take_along_axis(dists, negative, axis=1)
    hinge = jnp.maximum(d_ap - d_an + margin, 0.0)
    w = pair_ok.astype(jnp.float32)
    count = jnp.sum(w)
    denom = jnp.maximum(count, 1.0)
    loss = jnp.sum(hinge * w) / denom
    metrics = {
        "active": jnp.sum((hinge > 0) * w) / denom,
        "d_ap": jnp.sum(d_ap * w) / denom,
        "d_an": jnp.sum(d_an * w) / denom,
        "pairs": count,
    }
    return loss, metrics


# ----------------------------------------------------------------------------------------------------------------------
# Data and augmentation (host side, numpy + OpenCV)


class TrackData(NamedTuple):
    """Frames and their annotated boxes.

    Attributes:
        frames: one uint8 array (N_g, H_g, W_g, 3) per frame group (a video or clip set of one size), BGR.
        row_group, row_frame: (M,) int, the frame of each box row.
        row_box_xyxy: (M, 4) float boxes ``x1, y1, x2, y2`` in pixels of that frame (person or body boxes).
        row_identity: (M,) int identity label, or -1: a person shown in the mask only, never in the loss.
        row_anchor_ok: (M,) bool, rows that may be drawn as training samples (labelled, visible enough).
        row_landmarks5: (M, 5, 2) float RetinaFace-order landmarks in pixels (zeros where absent).
        row_has_landmarks: (M,) bool.
    """

    frames: tuple[np.ndarray, ...]
    row_group: np.ndarray
    row_frame: np.ndarray
    row_box_xyxy: np.ndarray
    row_identity: np.ndarray
    row_anchor_ok: np.ndarray
    row_landmarks5: np.ndarray
    row_has_landmarks: np.ndarray


def validate_track_data(data: TrackData) -> None:
    """Raise ValueError listing every inconsistency in ``data``."""
    m = len(data.row_group)
    problems = []
    shapes = {
        "row_frame": (m,),
        "row_box_xyxy": (m, 4),
        "row_identity": (m,),
        "row_anchor_ok": (m,),
        "row_landmarks5": (m, 5, 2),
        "row_has_landmarks": (m,),
    }
    for name, shape in shapes.items():
        got = np.shape(getattr(data, name))
        if got != shape:
            problems.append(f"{name}: expected shape {shape}, received {got}")
    for g, frames in enumerate(data.frames):
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            problems.append(
                f"frames[{g}]: expected uint8 (N, H, W, 3), received {frames.dtype} {frames.shape}"
            )
    if m and not problems:
        if data.row_group.min() < 0 or data.row_group.max() >= len(data.frames):
            problems.append(
                f"row_group: expected values in [0, {len(data.frames)}), received "
                f"[{data.row_group.min()}, {data.row_group.max()}]"
            )
        else:
            sizes = np.asarray([len(f) for f in data.frames])
            bad = (data.row_frame < 0) | (data.row_frame >= sizes[data.row_group])
            if bad.any():
                problems.append(
                    f"row_frame: {int(bad.sum())} rows point past the end of their frame group"
                )
        if (data.row_anchor_ok & (data.row_identity < 0)).any():
            problems.append("row_anchor_ok: rows with identity -1 cannot be training samples")
    if problems:
        raise ValueError("invalid TrackData: " + "; ".join(problems))


def save_track_data(path: str | Path, data: TrackData) -> Path:
    """Write ``data`` as an uncompressed ``.npz`` (``frames_<g>`` plus the ``row_*`` arrays); no pickles."""
    validate_track_data(data)
    arrays = {f"frames_{g}": f for g, f in enumerate(data.frames)}
    arrays.update({name: getattr(data, name) for name in TrackData._fields if name != "frames"})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)
    return path


def load_track_data(path: str | Path) -> TrackData:
    """Read a file written by :func:`save_track_data`."""
    with np.load(path, allow_pickle=False) as z:
        groups = sorted(
            (k for k in z.files if k.startswith("frames_")), key=lambda k: int(k.split("_")[1])
        )
        missing = [n for n in TrackData._fields if n != "frames" and n not in z.files]
        if missing or not groups:
            raise ValueError(
                f"{path}: expected frames_<g> and {list(TrackData._fields[1:])}, missing "
                f"{missing or ['frames_0']}"
            )
        data = TrackData(tuple(z[g] for g in groups), *(z[n] for n in TrackData._fields[1:]))
    validate_track_data(data)
    return data


def random_similarity(
    rng: np.random.Generator,
    centre_xy: np.ndarray,
    window_hw: tuple[int, int],
    max_rotation_deg: float,
    max_scale_change: float,
    centre_jitter: float,
) -> np.ndarray:
    """A random 2x3 frame-to-window similarity: rotation within +-max_rotation_deg, scale within 1 +- max_scale_change,
    the (jittered) ``centre_xy`` mapped to the window centre. OpenCV convention (pixel centres at integers)."""
    h, w = window_hw
    angle = math.radians(rng.uniform(-max_rotation_deg, max_rotation_deg))
    scale = rng.uniform(1.0 - max_scale_change, 1.0 + max_scale_change)
    jitter = rng.uniform(-centre_jitter, centre_jitter, size=2) * np.asarray([w, h])
    c, s = scale * math.cos(angle), scale * math.sin(angle)
    rot = np.asarray([[c, -s], [s, c]])
    target = np.asarray([(w - 1) / 2.0, (h - 1) / 2.0]) + jitter
    shift = target - rot @ np.asarray(centre_xy, np.float64)
    return np.concatenate([rot, shift[:, None]], axis=1)


def transform_points(m: np.ndarray, points_xy: np.ndarray) -> np.ndarray:
    """Apply a 2x3 affine matrix to (..., 2) points."""
    return points_xy @ m[:, :2].T + m[:, 2]


def transform_boxes(m: np.ndarray, boxes_xyxy: np.ndarray) -> np.ndarray:
    """The axis-aligned bounds of each (..., 4) box's four corners after the 2x3 affine ``m``."""
    x1, y1, x2, y2 = np.moveaxis(boxes_xyxy, -1, 0)
    corners = np.stack(
        [
            np.stack([x1, y1], -1),
            np.stack([x2, y1], -1),
            np.stack([x1, y2], -1),
            np.stack([x2, y2], -1),
        ],
        axis=-2,
    )
    moved = transform_points(m, corners)
    return np.concatenate([moved.min(axis=-2), moved.max(axis=-2)], axis=-1)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training settings (kept out of :class:`IdNetConfig`).

    Attributes:
        learning_rate: Adam step size.
        margin: triplet margin on squared distances of unit vectors (which lie in [0, 4]).
        num_hardest: negatives drawn among this many hardest (thesis: 3).
        ids_per_batch, samples_per_id: a batch holds P identities x K windows each.
        window_hw: training window (height, width) in pixels.
        max_boxes: box slots per window (the target first, then its nearest neighbours for the mask).
        max_rotation_deg, max_scale_change: augmentation ranges (thesis: 15 degrees, 30 %).
        centre_jitter: random shift of the target from the window centre, as a fraction of the window size.
        min_box_fraction: a neighbour box is kept when at least this fraction of its area lies in the window.
        seed: seeds parameters, sampling and mining.
    """

    learning_rate: float = 3e-4
    margin: float = 0.2
    num_hardest: int = 3
    ids_per_batch: int = 12
    samples_per_id: int = 4
    window_hw: tuple[int, int] = (128, 64)
    max_boxes: int = 8
    max_rotation_deg: float = 15.0
    max_scale_change: float = 0.3
    centre_jitter: float = 0.1
    min_box_fraction: float = 0.25
    seed: int = 0

    def __post_init__(self):
        object.__setattr__(self, "window_hw", tuple(int(v) for v in self.window_hw))
        problems = []
        if not self.learning_rate > 0:
            problems.append(f"learning_rate: expected > 0, received {self.learning_rate}")
        if not self.margin > 0:
            problems.append(f"margin: expected > 0, received {self.margin}")
        if self.num_hardest < 1:
            problems.append(f"num_hardest: expected >= 1, received {self.num_hardest}")
        if self.ids_per_batch < 2 or self.samples_per_id < 2:
            problems.append(
                f"ids_per_batch, samples_per_id: expected >= 2 each (triplets need a positive and a "
                f"negative), received {self.ids_per_batch}, {self.samples_per_id}"
            )
        if len(self.window_hw) != 2 or min(self.window_hw) < 16:
            problems.append(f"window_hw: expected (H, W) >= 16 pixels, received {self.window_hw}")
        if self.max_boxes < 1:
            problems.append(f"max_boxes: expected >= 1, received {self.max_boxes}")
        if not 0 <= self.max_rotation_deg <= 90:
            problems.append(
                f"max_rotation_deg: expected in [0, 90], received {self.max_rotation_deg}"
            )
        if not 0 <= self.max_scale_change < 1:
            problems.append(
                f"max_scale_change: expected in [0, 1), received {self.max_scale_change}"
            )
        if problems:
            raise ValueError("invalid TrainConfig: " + "; ".join(problems))

    @property
    def batch_size(self) -> int:
        return self.ids_per_batch * self.samples_per_id


class TripletBatchSampler:
    """Draws P identities x K samples per batch and cuts an augmented window around each sample.

    Batch ``b`` is a pure function of ``(seed, b)``, so a resumed run draws the same batches as an uninterrupted one.
    """

    def __init__(self, data: TrackData, config: TrainConfig):
        validate_track_data(data)
        self.data = data
        self.config = config
        anchors = np.flatnonzero(data.row_anchor_ok)
        ids = data.row_identity[anchors]
        self.by_identity = {int(i): anchors[ids == i] for i in np.unique(ids)}
        self.by_identity = {i: rows for i, rows in self.by_identity.items() if len(rows) >= 2}
        self.identities = np.asarray(sorted(self.by_identity), np.int64)
        if len(self.identities) < config.ids_per_batch:
            raise ValueError(
                f"TripletBatchSampler: need at least ids_per_batch={config.ids_per_batch} identities with two or "
                f"more usable rows, the data has {len(self.identities)}"
            )
        keys = data.row_group.astype(np.int64) * (1 << 32) + data.row_frame.astype(np.int64)
        order = np.argsort(keys, kind="stable")
        uniq, start = np.unique(keys[order], return_index=True)
        stop = np.append(start[1:], len(order))
        self._frame_rows = {int(k): order[a:b] for k, a, b in zip(uniq, start, stop)}

    def rows_of_frame(self, group: int, frame: int) -> np.ndarray:
        return self._frame_rows.get(int(group) * (1 << 32) + int(frame), np.zeros(0, np.int64))

    def window(
        self, rng: np.random.Generator, row: int, augment: bool = True
    ) -> dict[str, np.ndarray]:
        """One training window around box ``row``: image, boxes (target in slot 0), validity, landmarks."""
        import cv2

        cfg, d = self.config, self.data
        h, w = cfg.window_hw
        box = d.row_box_xyxy[row]
        centre = 0.5 * (box[:2] + box[2:])
        if augment:
            m = random_similarity(
                rng,
                centre,
                cfg.window_hw,
                cfg.max_rotation_deg,
                cfg.max_scale_change,
                cfg.centre_jitter,
            )
        else:
            m = random_similarity(rng, centre, cfg.window_hw, 0.0, 0.0, 0.0)
        frame = d.frames[d.row_group[row]][d.row_frame[row]]
        image = cv2.warpAffine(
            frame, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101
        )
        rows = self.rows_of_frame(d.row_group[row], d.row_frame[row])
        rows = np.concatenate([[row], rows[rows != row]])
        boxes = transform_boxes(m, d.row_box_xyxy[rows])
        clipped = np.stack(
            [
                np.clip(boxes[:, 0], 0, w),
                np.clip(boxes[:, 1], 0, h),
                np.clip(boxes[:, 2], 0, w),
                np.clip(boxes[:, 3], 0, h),
            ],
            axis=-1,
        )
        area = np.prod(np.maximum(boxes[:, 2:] - boxes[:, :2], 1e-6), axis=-1)
        kept = np.prod(np.maximum(clipped[:, 2:] - clipped[:, :2], 0.0), axis=-1)
        keep = kept >= cfg.min_box_fraction * area
        keep[0] = True
        cx = 0.5 * (clipped[:, 0] + clipped[:, 2]) - 0.5 * (clipped[0, 0] + clipped[0, 2])
        cy = 0.5 * (clipped[:, 1] + clipped[:, 3]) - 0.5 * (clipped[0, 1] + clipped[0, 3])
        near = np.argsort(np.where(keep, cx * cx + cy * cy, np.inf), kind="stable")
        near = near[keep[near]][: cfg.max_boxes]
        k = cfg.max_boxes
        out_boxes = np.zeros((k, 4), np.float32)
        out_valid = np.zeros((k,), bool)
        out_lmk = np.zeros((k, 5, 2), np.float32)
        out_lmk_valid = np.zeros((k,), bool)
        n = len(near)
        out_boxes[:n] = clipped[near]
        out_valid[:n] = True
        src = rows[near]
        out_lmk[:n] = transform_points(m, d.row_landmarks5[src])
        out_lmk_valid[:n] = d.row_has_landmarks[src]
        return {
            "images": image,
            "boxes": out_boxes,
            "valid": out_valid,
            "landmarks": out_lmk,
            "landmarks_valid": out_lmk_valid,
        }

    def batch(self, index: int) -> dict[str, np.ndarray]:
        """Batch number ``index``: images (B, h, w, 3) uint8, boxes (B, max_boxes, 4), valid, landmarks (B, max_boxes,
        5, 2), landmarks_valid and labels (B,) int32."""
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, int(index)])
        chosen = rng.choice(self.identities, size=cfg.ids_per_batch, replace=False)
        rows, labels = [], []
        for ident in chosen:
            pool = self.by_identity[int(ident)]
            rows.extend(
                rng.choice(pool, size=cfg.samples_per_id, replace=len(pool) < cfg.samples_per_id)
            )
            labels.extend([int(ident)] * cfg.samples_per_id)
        windows = [self.window(rng, int(r)) for r in rows]
        out = {key: np.stack([wd[key] for wd in windows]) for key in windows[0]}
        out["labels"] = np.asarray(labels, np.int32)
        return out


# ----------------------------------------------------------------------------------------------------------------------
# Training state, step and checkpoints


class TrainState(NamedTuple):
    """Everything a resumed run needs: params, Adam state, step counter and the raw PRNG key data (uint32)."""

    params: Any
    opt_state: Any
    step: jax.Array
    key: jax.Array


def make_optimizer(train_config: TrainConfig):
    import optax

    return optax.adam(train_config.learning_rate)


def init_train_state(idnet_config: IdNetConfig, train_config: TrainConfig) -> TrainState:
    key = jax.random.key(train_config.seed)
    pkey, skey = jax.random.split(key)
    params = init_idnet(idnet_config, pkey)
    opt_state = make_optimizer(train_config).init(params)
    return TrainState(params, opt_state, jnp.zeros((), jnp.int32), jax.random.key_data(skey))


def batch_loss(
    params: dict,
    idnet_config: IdNetConfig,
    train_config: TrainConfig,
    batch: dict[str, Array],
    key: jax.Array,
) -> tuple[Float[Array, ""], dict]:
    """Triplet loss of one batch: the target (slot 0) embedding of every window."""
    emb, _ = embed_boxes(
        params,
        idnet_config,
        batch["images"],
        batch["boxes"],
        batch["valid"],
        batch["landmarks"],
        batch["landmarks_valid"],
        camera_loop=False,
    )
    return triplet_loss(
        emb[:, 0],
        batch["labels"],
        batch["valid"][:, 0],
        key,
        margin=train_config.margin,
        num_hardest=train_config.num_hardest,
    )


@functools.lru_cache(maxsize=8)
def make_train_step(idnet_config: IdNetConfig, train_config: TrainConfig):
    """A jitted ``step(state, batch) -> (state, metrics)`` (the state is donated); cached per config pair, so repeated
    runs in one process compile once."""
    import optax

    tx = make_optimizer(train_config)

    def step(state: TrainState, batch: dict[str, Array]) -> tuple[TrainState, dict]:
        key = jax.random.wrap_key_data(state.key)
        key, sub = jax.random.split(key)
        grad_fn = jax.value_and_grad(batch_loss, has_aux=True)
        (loss, metrics), grads = grad_fn(state.params, idnet_config, train_config, batch, sub)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        new = TrainState(params, opt_state, state.step + 1, jax.random.key_data(key))
        return new, {**metrics, "loss": loss}

    return jax.jit(step, donate_argnums=(0,))


def _checkpoint_manager(directory: Path, max_to_keep: int = 2):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
    return ocp.CheckpointManager(Path(directory).absolute(), options=options)


def save_checkpoint(directory: str | Path, state: TrainState, max_to_keep: int = 2) -> int:
    """Save ``state`` as ``directory/<step>`` (orbax), keeping the newest ``max_to_keep``; returns the step."""
    import orbax.checkpoint as ocp

    step = int(state.step)
    mgr = _checkpoint_manager(Path(directory), max_to_keep)
    tree = jax.tree_util.tree_map(jnp.asarray, state._asdict())
    mgr.save(step, args=ocp.args.StandardSave(tree), force=True)
    mgr.wait_until_finished()
    mgr.close()
    return step


def latest_checkpoint_step(directory: str | Path) -> int | None:
    directory = Path(directory)
    if not directory.is_dir():
        return None
    mgr = _checkpoint_manager(directory)
    step = mgr.latest_step()
    mgr.close()
    return step


def restore_checkpoint(
    directory: str | Path, like: TrainState, step: int | None = None
) -> TrainState:
    """Restore the checkpoint at ``step`` (default the latest) into the structure of ``like``."""
    import orbax.checkpoint as ocp

    mgr = _checkpoint_manager(Path(directory))
    step = mgr.latest_step() if step is None else step
    if step is None:
        mgr.close()
        raise FileNotFoundError(
            f"restore_checkpoint: expected a checkpoint in {directory}, found none"
        )
    abstract = jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), like._asdict()
    )
    tree = mgr.restore(step, args=ocp.args.StandardRestore(abstract))
    mgr.close()
    return TrainState(**tree)


def train(
    data: TrackData,
    out_dir: str | Path,
    *,
    idnet_config: IdNetConfig | None = None,
    train_config: TrainConfig | None = None,
    steps: int = 1000,
    max_minutes: float | None = None,
    checkpoint_every: int = 50,
    log_every: int = 10,
    fresh: bool = False,
    meta: dict | None = None,
    log=print,
) -> TrainState:
    """Train (or resume training) and export the params to ``out_dir/idnet``.

    Args:
        data: the training data.
        out_dir: run folder; ``ckpt/`` holds orbax checkpoints, ``idnet/`` the exported params, ``run.json`` the
            configs. A run with an existing checkpoint resumes from it unless ``fresh``.
        idnet_config, train_config: default thesis network and :class:`TrainConfig` defaults; on resume they must
            match the ones recorded in ``run.json``.
        steps: total steps (a resumed run continues up to this count).
        max_minutes: stop (and checkpoint) after this much wall time, if given.
        checkpoint_every: steps between checkpoints.
        log_every: steps between log lines (each log line waits for the device).
        meta: extra information recorded in the export (data split, source).
        log: callable taking one string.

    Returns:
        The final :class:`TrainState`.
    """
    idnet_config = idnet_config or IdNetConfig.thesis()
    train_config = train_config or TrainConfig()
    out_dir = Path(out_dir).absolute()
    ckpt_dir = out_dir / "ckpt"
    out_dir.mkdir(parents=True, exist_ok=True)
    run_record = {
        "idnet_config": idnet_config.to_dict(),
        "train_config": dataclasses.asdict(train_config),
    }
    run_path = out_dir / "run.json"
    sampler = TripletBatchSampler(data, train_config)
    state = init_train_state(idnet_config, train_config)
    start_step = 0
    latest = None if fresh else latest_checkpoint_step(ckpt_dir)
    if latest is not None:
        if run_path.is_file():
            old = json.loads(run_path.read_text())
            old_cmp = {k: old.get(k) for k in run_record}
            if json.loads(json.dumps(run_record)) != old_cmp:
                raise ValueError(
                    f"train: {out_dir} holds a run with other settings ({old_cmp}), received {run_record}; use "
                    f"another --out or --fresh"
                )
        state = restore_checkpoint(ckpt_dir, state)
        start_step = int(state.step)
        log(f"resumed from {ckpt_dir}/{start_step}")
    elif fresh and ckpt_dir.exists():
        import shutil

        shutil.rmtree(ckpt_dir)
    run_path.write_text(json.dumps({**run_record, "meta": meta or {}}, indent=2, sort_keys=True))

    step_fn = make_train_step(idnet_config, train_config)
    t0 = time.perf_counter()
    seen = 0
    last_saved = start_step
    export_meta = {"train_config": dataclasses.asdict(train_config), **(meta or {})}
    step = start_step
    while step < steps:
        batch = sampler.batch(step)
        state, metrics = step_fn(state, batch)
        step += 1
        seen += train_config.batch_size
        elapsed = time.perf_counter() - t0
        if step % log_every == 0 or step == steps:
            m = {k: float(v) for k, v in jax.device_get(metrics).items()}
            log(
                json.dumps(
                    {
                        "step": step,
                        "elapsed_s": round(elapsed, 1),
                        "examples_per_s": round(seen / max(elapsed, 1e-9), 2),
                        **{k: round(v, 5) for k, v in m.items()},
                    }
                )
            )
        out_of_time = max_minutes is not None and elapsed > 60.0 * max_minutes
        if step % checkpoint_every == 0 or step == steps or out_of_time:
            save_checkpoint(ckpt_dir, state)
            save_idnet(out_dir / "idnet", state.params, idnet_config, {**export_meta, "step": step})
            last_saved = step
        if out_of_time:
            log(f"stopping after {elapsed / 60:.1f} min at step {step} (max_minutes={max_minutes})")
            break
    if last_saved != step:
        save_checkpoint(ckpt_dir, state)
        save_idnet(out_dir / "idnet", state.params, idnet_config, {**export_meta, "step": step})
    return state


def add_training_arguments(p: argparse.ArgumentParser, learning_rate: float | None = None) -> None:
    """The network and optimisation options shared by this module's CLI and experiments/train_idnet.py
    (``learning_rate``: another default for ``--lr`` than :class:`TrainConfig`'s)."""
    d = TrainConfig()
    lr = d.learning_rate if learning_rate is None else learning_rate
    p.add_argument(
        "--preset",
        choices=("thesis", "tiny"),
        default="thesis",
        help="network preset (default thesis)",
    )
    p.add_argument(
        "--lr",
        type=float,
        default=lr,
        help=f"Adam learning rate (default {lr})",
    )
    p.add_argument(
        "--margin", type=float, default=d.margin, help=f"triplet margin (default {d.margin})"
    )
    p.add_argument(
        "--ids-per-batch", type=int, default=d.ids_per_batch, help=f"P (default {d.ids_per_batch})"
    )
    p.add_argument(
        "--samples-per-id",
        type=int,
        default=d.samples_per_id,
        help=f"K (default {d.samples_per_id})",
    )
    p.add_argument(
        "--window",
        type=int,
        nargs=2,
        default=d.window_hw,
        metavar=("H", "W"),
        help=f"training window in pixels (default {d.window_hw[0]} {d.window_hw[1]})",
    )


def build_parser() -> argparse.ArgumentParser:
    d = TrainConfig()
    p = argparse.ArgumentParser(
        prog="python -m jaxface.idnet_train",
        description="Train the identity network with a triplet loss; resumes from DIR/ckpt when present.",
    )
    p.add_argument(
        "--dataset",
        required=True,
        help="TrackData .npz (built by python -m experiments.train_idnet --dataset-out FILE)",
    )
    p.add_argument(
        "--out", required=True, help="run folder: ckpt/ (orbax), idnet/ (exported params), run.json"
    )
    p.add_argument(
        "--steps", type=int, default=1000, help="total optimisation steps (default 1000)"
    )
    p.add_argument(
        "--max-minutes", type=float, default=None, help="wall-time limit in minutes (default none)"
    )
    add_training_arguments(p)
    p.add_argument("--seed", type=int, default=d.seed, help=f"seed (default {d.seed})")
    p.add_argument(
        "--checkpoint-every", type=int, default=50, help="steps between checkpoints (default 50)"
    )
    p.add_argument("--log-every", type=int, default=10, help="steps between log lines (default 10)")
    p.add_argument(
        "--fresh", action="store_true", help="ignore (and delete) existing checkpoints in --out"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        data = load_track_data(args.dataset)
        tcfg = TrainConfig(
            learning_rate=args.lr,
            margin=args.margin,
            ids_per_batch=args.ids_per_batch,
            samples_per_id=args.samples_per_id,
            window_hw=tuple(args.window),
            seed=args.seed,
        )
        icfg = IdNetConfig.thesis() if args.preset == "thesis" else IdNetConfig.tiny()
        train(
            data,
            args.out,
            idnet_config=icfg,
            train_config=tcfg,
            steps=args.steps,
            max_minutes=args.max_minutes,
            checkpoint_every=args.checkpoint_every,
            log_every=args.log_every,
            fresh=args.fresh,
            meta={"dataset": str(args.dataset)},
            log=lambda s: print(s, flush=True),
        )
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

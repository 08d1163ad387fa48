"""The compiled steps of the online pass, pure functions of explicit params and arrays."""

from typing import NamedTuple

import jax.numpy as jnp

import tracking
from jaxface.detector import (
    FaceDetections,
    detect_faces,
    detections_from_heads,
)
from jaxface.exported import cached_jit
from jaxface.models.mobilefacenet import l2_normalize, preprocess
from jaxface.ops.align import align_faces, template_for
from jaxface.recognizer import _network, embed_faces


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


@cached_jit(static_argnames=("config",))
def align_for_network(frames_uint8, cams, landmarks5, valid, *, config):
    """The recogniser's inputs of N faces, each from its camera's frame, aligned and preprocessed as
    :func:`jaxface.recognizer.embed_faces` does: (N, h, w, 3) float32 and the mask (N,). The batched embedding of
    the default mode (:class:`jaxface.job.embedding_queue.EmbeddingQueue`) aligns a step's faces with this at their
    step and embeds many steps' together with :func:`embed_network_inputs`. A face's inputs do not depend on the
    other faces of the call nor on its bucket (``tests/job/test_embedding_queue.py``)."""
    crop_hw = tuple(config.input_size)
    crops, _, ok = align_faces(
        frames_uint8[cams], landmarks5, valid, crop_hw=crop_hw, template=template_for(crop_hw)
    )
    n = crops.shape[0] * crops.shape[1]
    return preprocess(crops.reshape(n, *crop_hw, 3), config), ok.reshape(n)


@cached_jit(static_argnames=("config", "chunk_size"))
def embed_network_inputs(rec_params, inputs, ok, count, *, config, chunk_size):
    """L2-normalised embeddings (N, D) of :func:`align_for_network`'s inputs; only the chunks holding rows
    ``[0, count)`` are computed (``count`` traced), zero rows where ``ok`` is False. Called with one fixed N
    (``EMBED_BATCH``), so a face's embedding never depends on how many faces came with it."""
    emb = l2_normalize(_network(rec_params, inputs, config, chunk_size, count))
    return jnp.where(ok[:, None], emb, 0.0)

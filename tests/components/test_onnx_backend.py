"""The onnxruntime path (jaxface.onnx_export + jaxface.ort_backend) against the SAME golden fixtures and tolerances as
tests/models/test_retinaface.py and tests/models/test_mobilefacenet.py; border-exact canvases, odd sizes, batches of 1 and 4."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import RETINAFACE_FIXTURES, require_shared, retinaface_fixture, retinaface_model_name

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

from jaxface.detector import DetectorConfig, detections_from_heads, letterbox  # noqa: E402
from jaxface.models.retinaface import RetinaFace, level_sizes  # noqa: E402
from jaxface.ops.boxes import iou_matrix  # noqa: E402
from jaxface.ort_backend import BACKENDS, OrtDetector, OrtRecognizer  # noqa: E402
from jaxface.recognizer import Recognizer  # noqa: E402

FIXTURES = RETINAFACE_FIXTURES
ATOL, RTOL = 1e-4, 1e-5  # tests/models/test_retinaface.py's raw-head tolerance
MARGIN = (37, 5)  # tests/ops/test_border_exact.py's odd canvas margins
RECOGNIZERS = {  # converted name -> fixture (tests/models/test_mobilefacenet.py's VARIANTS)
    "mobilefacenet": "mobilefacenet_foamliu.npz",
    "mobilefacenet_xiaoccer": "mobilefacenet_xiaoccer.npz",
    "mobilefacenet512": "mobilefacenet512_random_init.npz",
}


@pytest.fixture(scope="module")
def ort_detectors(detectors):
    return {name: OrtDetector.from_detector(det, threads=2) for name, det in detectors.items()}


@pytest.fixture(scope="module")
def ort_recognizers(weights_dir):
    out = {}

    def get(name):
        if name not in out:
            rec = Recognizer(weights_dir, name)
            out[name] = (rec, OrtRecognizer.from_recognizer(rec, threads=2))
        return out[name]

    return get


def _valid_region(heads, config, canvas_hw, image_hw, k):
    """The rows of a canvas head (P, k) that belong to the image's own feature maps, in the image's prior order."""
    out, start = [], 0
    for (fh, fw), (vh, vw) in zip(level_sizes(config, *canvas_hw), level_sizes(config, *image_hw)):
        n = fh * fw * config.num_anchors
        out.append(heads[start : start + n].reshape(fh, fw, -1, k)[:vh, :vw].reshape(-1, k))
        start += n
    return np.concatenate(out)


def _assert_heads_close(got, ref, what):
    assert got.shape == ref.shape, f"{what}: shape {got.shape}, expected {ref.shape}"
    err = np.abs(got - ref)
    assert (err <= ATOL + RTOL * np.abs(ref)).all(), f"{what}: max abs error {err.max():.3g}"
    assert err.max() < 2e-4


@pytest.mark.parametrize("name", FIXTURES)
def test_raw_heads_match_upstream(ort_detectors, name):
    """Alone (the plain graph) and on a larger canvas padded with noise (the masked graph)."""
    d = retinaface_fixture(name)
    ort = ort_detectors[retinaface_model_name(name)]
    img = d["image_bgr"]
    h, w = img.shape[:2]
    alone = ort.heads(img[None], [[h, w]])
    rng = np.random.default_rng(3)
    canvas = rng.integers(0, 256, (1, h + MARGIN[0], w + MARGIN[1], 3), dtype=np.uint8)
    canvas[0, :h, :w] = img
    placed = ort.heads(canvas, [[h, w]])
    for key, k, a, p in zip(("loc", "conf", "landms"), (4, 2, 10), alone, placed):
        _assert_heads_close(a[0], d[key], f"{name} {key} alone")
        region = _valid_region(p[0], ort.model_config, canvas.shape[1:3], (h, w), k)
        _assert_heads_close(region, d[key], f"{name} {key} on a canvas")
        scale = max(1.0, float(np.abs(d[key]).max()))
        assert np.abs(region - a[0]).max() <= 1e-5 * scale, f"{key}: canvas vs alone"


def test_canvas_check_can_fail(ort_detectors):
    """The canvas comparison above detects a missing mask: the plain graph on the same canvas is off at the border."""
    d = retinaface_fixture("group_odd_357x533")
    ort = ort_detectors["retinaface"]
    img = d["image_bgr"]
    h, w = img.shape[:2]
    canvas, _ = letterbox([img], (h + 27, w + 107), ort.model_config.mean_bgr)
    # image_hw equal to the canvas size selects the plain (unmasked) graph
    conf = ort.heads(canvas, [canvas.shape[1:3]])[1][0]
    region = _valid_region(conf, ort.model_config, canvas.shape[1:3], (h, w), 2)
    assert np.abs(region - d["conf"]).max() > 1e-3


def test_border_exact_graph_on_a_canvas_equals_the_frame_alone(detectors):
    """The exported graph with in-graph masking (retinaface_graph(border_exact=True), image_hw input): on a canvas
    padded with noise the frame's heads are those of the frame alone and of upstream."""
    from jaxface.onnx_export import retinaface_graph
    from jaxface.ort_backend import make_session

    det = detectors["retinaface"]
    params = jax.tree_util.tree_map(np.asarray, det.params)
    session = make_session(retinaface_graph(params, det.model_config, border_exact=True), 2)
    d = retinaface_fixture("group_odd_357x533")
    img = d["image_bgr"]
    h, w = img.shape[:2]
    canvas = np.random.default_rng(5).integers(0, 256, (2, h + 27, w + 107, 3), dtype=np.uint8)
    canvas[0, :h, :w] = img
    canvas[1, : h - 100, : w - 3] = img[: h - 100, : w - 3]  # a second frame of another size
    hw = np.array([[h, w], [h - 100, w - 3]], np.int32)
    placed = session.run(None, {"frames": canvas, "image_hw": hw})
    alone = session.run(None, {"frames": img[None], "image_hw": hw[:1]})
    for key, k, p, a in zip(("loc", "conf", "landms"), (4, 2, 10), placed, alone):
        _assert_heads_close(a[0], d[key], f"{key} alone")
        region = _valid_region(p[0], det.model_config, canvas.shape[1:3], (h, w), k)
        assert np.abs(region - a[0]).max() <= 1e-5 * max(1.0, float(np.abs(d[key]).max())), key


def _post(heads, hw, canvas_hw, config, det_config):
    fn = jax.jit(
        detections_from_heads,
        static_argnames=("canvas_hw", "model_config", "pre_nms_topk", "max_faces"),
    )
    return jax.device_get(
        fn(
            *(jnp.asarray(x) for x in heads),
            jnp.asarray(hw, jnp.int32),
            jnp.float32(det_config.min_score),
            jnp.float32(det_config.nms_iou),
            canvas_hw=tuple(canvas_hw),
            model_config=config,
            pre_nms_topk=det_config.pre_nms_topk,
            max_faces=det_config.max_faces,
        )
    )


@pytest.mark.parametrize("name", FIXTURES)
def test_postprocessed_detections_match_upstream(ort_detectors, name):
    """ORT heads + the JAX post-processing give the upstream detections (test_retinaface's checks)."""
    d = retinaface_fixture(name)
    ort = ort_detectors[retinaface_model_name(name)]
    img = d["image_bgr"]
    hw = np.array([img.shape[:2]], np.int32)
    out = _post(
        ort.heads(img[None], hw), hw, img.shape[:2], ort.model_config, DetectorConfig.reference()
    )
    valid = out.valid[0]
    boxes, scores, lmk = out.boxes[0][valid], out.scores[0][valid], out.landmarks[0][valid]
    ref = d["dets"]
    assert len(boxes) == len(ref), "different number of detections"
    if len(ref) == 0:
        return
    iou = np.asarray(iou_matrix(jnp.asarray(ref[:, :4]), jnp.asarray(boxes)))
    match = iou.argmax(axis=1)
    assert len(set(match.tolist())) == len(ref)
    assert iou.max(axis=1).min() >= 0.99
    np.testing.assert_allclose(scores[match], ref[:, 4], atol=1e-4)
    np.testing.assert_allclose(lmk[match].reshape(-1, 10), d["dets_landms"], atol=2e-3)
    assert (np.diff(scores) <= 0).all()


def test_batch_of_four_mixed_sizes_equals_each_alone(ort_detectors):
    """Batch 4 on one canvas (masked graph) = batch 1 of each frame alone (plain graph), heads to 1e-5."""
    ort = ort_detectors["retinaface"]
    names = ("group_odd_357x533", "hamilton_f100_640x360", "noise_240x320", "obama_biden_1000x714")
    frames = [retinaface_fixture(n)["image_bgr"] for n in names]
    canvas_hw = (max(f.shape[0] for f in frames), max(f.shape[1] for f in frames))
    canvas, sizes = letterbox(frames, canvas_hw, ort.model_config.mean_bgr)
    batched = ort.heads(canvas, sizes)
    for i, f in enumerate(frames):
        alone = ort.heads(f[None], [f.shape[:2]])
        for j, k in enumerate((4, 2, 10)):
            region = _valid_region(batched[j][i], ort.model_config, canvas_hw, f.shape[:2], k)
            scale = max(1.0, float(np.abs(alone[j]).max()))
            assert np.abs(region - alone[j][0]).max() <= 1e-5 * scale, (names[i], k)


@pytest.mark.parametrize("hw", [(1, 1), (33, 47), (97, 31), (250, 3)])
def test_odd_sizes_match_the_flax_network(ort_detectors, detectors, hw):
    """Sizes the fixtures do not have (down to 1x1): ORT equals our Flax network (parity tolerance), batch 2."""
    ort, det = ort_detectors["retinaface"], detectors["retinaface"]
    frames = np.random.default_rng(hw[0] * 1000 + hw[1]).integers(0, 256, (2, *hw, 3), np.uint8)
    x = frames.astype(np.float32) - np.asarray(det.model_config.mean_bgr, np.float32)
    ref, _ = jax.jit(lambda p, x: RetinaFace(det.model_config).apply({"params": p}, x))(
        det.params, x
    )
    got = ort.heads(frames, [hw, hw])
    for key, g in zip(("loc", "conf", "landms"), got):
        _assert_heads_close(g, np.asarray(ref[key]), f"{hw} {key}")


def test_detector_refuses_bad_input(ort_detectors):
    ort = ort_detectors["retinaface"]
    with pytest.raises(ValueError, match=r"uint8 BGR, got \(4, 4, 3\)"):
        ort.heads(np.zeros((4, 4, 3), np.uint8), [[4, 4]])
    with pytest.raises(ValueError, match="uint8 BGR, got .*float32"):
        ort.heads(np.zeros((1, 4, 4, 3), np.float32), [[4, 4]])
    with pytest.raises(ValueError, match=r"image_hw must be \(N=2, 2\)"):
        ort.heads(np.zeros((2, 4, 4, 3), np.uint8), [[4, 4]])


def _cosine(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return (a * b).sum(-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)


@pytest.mark.parametrize("name", list(RECOGNIZERS))
def test_recognizer_golden_parity(ort_recognizers, name):
    """Cosine > 0.9999 for every face from the fixture's BGR crops (the graph's own normalisation), and the raw
    values to test_mobilefacenet's tolerance; batch 1 gives what the batch of 33 gives."""
    rec, ort = ort_recognizers(name)
    data = np.load(require_shared("fixtures", RECOGNIZERS[name]))
    crops, expected = data["crops_bgr"], data["embedding"]
    got = ort.raw(crops)
    cos = _cosine(got, expected)
    assert cos.min() > 0.9999, f"{name}: worst cosine {cos.min():.6f} (face {cos.argmin()})"
    if rec.config.variant != "insightface":  # its upstream output is L2-normalised already
        np.testing.assert_allclose(got, expected, atol=2e-3 * np.abs(expected).max())
    one = np.concatenate([ort.raw(crops[i : i + 1]) for i in (0, 7, 32)])
    np.testing.assert_allclose(one, got[[0, 7, 32]], atol=1e-5 * np.abs(got).max())
    # uint8 and float crops are the same input
    np.testing.assert_array_equal(
        ort.raw(crops.astype(np.uint8)), ort.raw(crops.astype(np.float32))
    )


@pytest.mark.parametrize("name", list(RECOGNIZERS))
def test_recognizer_unit_embeddings_match_the_jax_recognizer(ort_recognizers, name):
    rec, ort = ort_recognizers(name)
    crops = np.load(require_shared("fixtures", RECOGNIZERS[name]))["crops_bgr"]
    a, b = ort.embed(crops), rec.embed_aligned(crops)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
    assert _cosine(a, b).min() > 0.99999
    assert ort.embed(np.zeros((0, *rec.input_size, 3), np.uint8)).shape == (0, rec.embedding_size)


def test_recognizer_refuses_bad_input(ort_recognizers):
    rec, ort = ort_recognizers("mobilefacenet")
    with pytest.raises(
        ValueError, match=r"expects aligned crops \(N, 112, 112, 3\), got \(2, 112, 96, 3\)"
    ):
        ort.raw(np.zeros((2, 112, 96, 3), np.uint8))


def test_backend_is_validated():
    from jaxface.job.config import PipelineConfig

    assert PipelineConfig().backend == "jax"
    with pytest.raises(ValueError, match="backend must be 'jax' or 'onnxruntime', got 'tensorrt'"):
        PipelineConfig(backend="tensorrt")


def _hamilton(count):
    import cv2

    cap = cv2.VideoCapture(str(require_shared("data", "videos", "fr_short_hamilton_clip.mp4")))
    frames = []
    while len(frames) < count:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    return np.stack(frames)


@pytest.mark.slow
def test_job_rows_equal_with_either_backend(weights_dir, tmp_path):
    """The same job with backend 'jax' and 'onnxruntime': two cameras of different sizes (so one runs on a larger
    canvas), a gallery of the clip's two people; the same rows, track ids and names, boxes to 0.05 px."""
    from jaxface.gallery import Gallery
    from jaxface.images import read_image
    from jaxface.job.config import PipelineConfig
    from jaxface.pipeline import FacePipeline

    frames = _hamilton(120)[90:120]  # Lin-Manuel Miranda alone on stage
    cameras = [frames, np.ascontiguousarray(frames[:, 7:340, 11:600])]
    pipes = {b: FacePipeline(None, weights_dir, config=PipelineConfig(backend=b)) for b in BACKENDS}
    assert pipes["onnxruntime"].ort is not None and pipes["jax"].ort is None
    gallery = Gallery.create(tmp_path / "people.db", pipes["jax"].recognizer.identity)
    for person in ("lin_manuel_miranda", "alex_lacamoire"):
        for photo in sorted(require_shared("data", "identities", person).iterdir())[:3]:
            image, _ = read_image(photo)
            det = pipes["jax"].detector.detect([image])[0]
            if len(det) == 1:
                emb = pipes["jax"].recognizer.embed_image(image, det.landmarks)
                gallery.add_photo(person, emb[0], photo.name)
    rows = {}
    for b, pipe in pipes.items():
        pipe.gallery, pipe.threshold = gallery, gallery.threshold
        rows[b] = pipe.process(cameras)
    for cam_jax, cam_ort in zip(rows["jax"], rows["onnxruntime"]):
        assert len(cam_jax) == len(cam_ort) > 20
        for a, b in zip(cam_jax, cam_ort):
            assert (a.frame, a.track_id, a.identity) == (b.frame, b.track_id, b.identity)
            np.testing.assert_allclose(a.box_xyxy, b.box_xyxy, atol=0.05)
            assert abs(a.similarity - b.similarity) < 1e-3
    assert any(r.identity == "lin_manuel_miranda" for r in rows["onnxruntime"][0])


def test_cli_backend_without_onnxruntime_is_a_clear_argument_error(monkeypatch):
    import jaxface.ort_backend
    from jaxface.commands.common import check_backend

    check_backend("jax")
    check_backend("onnxruntime")  # installed here
    monkeypatch.setattr(jaxface.ort_backend, "available", lambda: False)
    check_backend("jax")
    with pytest.raises(
        ValueError, match=r"--backend onnxruntime needs .*pip install 'jaxface\[onnx\]'"
    ):
        check_backend("onnxruntime")


def test_export_command_writes_a_loadable_graph_and_refuses_unknown_models(
    weights_dir, tmp_path, capsys
):
    import onnxruntime as ort

    from jaxface.onnx_export import main

    out = tmp_path / "mfn.onnx"
    assert main([str(weights_dir), "mobilefacenet", str(out)]) == 0
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert len(session.get_inputs()) == 1 and len(session.get_outputs()) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["mfn.onnx"]  # no temporary left beside it
    assert main([str(weights_dir), "no_such_model", str(tmp_path / "x.onnx")]) == 2
    assert "error:" in capsys.readouterr().err and not (tmp_path / "x.onnx").exists()
    # an output folder that does not exist: exit 1, nothing written
    assert main([str(weights_dir), "mobilefacenet", str(tmp_path / "missing" / "m.onnx")]) == 1

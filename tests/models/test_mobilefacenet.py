"""MobileFaceNet: golden-fixture parity for the three layouts, conversion errors, configs, the recogniser."""

import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import require_shared

from jaxface.models.mobilefacenet import (
    MobileFaceNet,
    MobileFaceNetConfig,
    l2_normalize,
    preprocess,
)
from jaxface.recognizer import Recognizer, bucket_size, embed_faces
from weights_convert import mobilefacenet as convert_mfn
from weights_convert.common import ConversionError
from weights_convert.torch_reader import extract_state_dict, load_checkpoint

VARIANTS = {
    # layout: (checkpoint, fixture, default weights name)
    "foamliu": ("mobilefacenet_foamliu_112x112.pt", "mobilefacenet_foamliu.npz", "mobilefacenet"),
    "xiaoccer": (
        "mobilefacenet_xiaoccer_112x96.ckpt",
        "mobilefacenet_xiaoccer.npz",
        "mobilefacenet_xiaoccer",
    ),
    "insightface": (
        "mobilefacenet512_random_init.pth",
        "mobilefacenet512_random_init.npz",
        "mobilefacenet512",
    ),
}

_checkpoints: dict = {}


def checkpoint(layout):
    if layout not in _checkpoints:
        _checkpoints[layout] = load_checkpoint(require_shared("weights", VARIANTS[layout][0]))
    return _checkpoints[layout]


def cosine(a, b):
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return (a * b).sum(-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)


@pytest.fixture(scope="module")
def converted():
    out = {}

    def get(layout):
        if layout not in out:
            params, config, meta = convert_mfn.convert(
                checkpoint(layout), VARIANTS[layout][0], verify_forward=False
            )
            out[layout] = (
                jax.tree_util.tree_map(jnp.asarray, params),
                MobileFaceNetConfig.from_dict(config),
                meta,
            )
        return out[layout]

    return get


@pytest.mark.parametrize("layout", list(VARIANTS))
def test_golden_parity(converted, layout):
    """Cosine > 0.9999 for every face, from the fixture's exact model input AND from the BGR crops through our own
    preprocessing (one compiled network per variant)."""
    params, cfg, meta = converted(layout)
    data = np.load(require_shared("fixtures", VARIANTS[layout][1]))
    assert meta["layout"] == layout and cfg.variant == layout
    model = MobileFaceNet(cfg)
    net = jax.jit(lambda p, x: model.apply({"params": p}, x)[0])
    x_fixture = jnp.asarray(data["input_nchw"].transpose(0, 2, 3, 1))
    x_ours = jax.jit(lambda c: preprocess(c, cfg))(jnp.asarray(data["crops_bgr"]))
    np.testing.assert_allclose(np.asarray(x_ours), np.asarray(x_fixture), atol=1e-5)
    expected = data["embedding"]
    both = np.asarray(net(params, jnp.concatenate([x_fixture, x_ours])))
    for name, got in (("input_nchw", both[: len(expected)]), ("crops_bgr", both[len(expected) :])):
        cos = cosine(got, expected)
        assert cos.min() > 0.9999, (
            f"{layout} from {name}: worst cosine {cos.min():.6f} (face {cos.argmin()})"
        )
    if (
        layout != "insightface"
    ):  # its upstream output is L2-normalised already; ours is raw, like the other two
        np.testing.assert_allclose(
            both[: len(expected)], expected, atol=2e-3 * np.abs(expected).max()
        )


def test_layout_detection_and_names():
    for layout, (_, _, name) in VARIANTS.items():
        obj = checkpoint(layout)
        assert convert_mfn.matches(obj)
        assert convert_mfn.detect_layout(extract_state_dict(obj)) == layout
        assert convert_mfn.default_name(obj) == name
    cfg = convert_mfn.infer_config(extract_state_dict(checkpoint("xiaoccer")), "xiaoccer")
    assert cfg.input_size == (112, 96) and cfg.gdc_kernel == (7, 6) and cfg.embedding_size == 128
    cfg = convert_mfn.infer_config(extract_state_dict(checkpoint("insightface")), "insightface")
    assert cfg.embedding_size == 512


def test_doctored_checkpoint_lists_every_mismatch():
    """A missing key, an unexpected key and a wrong shape: one ConversionError naming all three."""
    state = dict(extract_state_dict(checkpoint("foamliu")))
    del state["features.3.conv.1.1.running_var"]
    state["features.99.conv.0.0.weight"] = np.zeros((4, 4, 1, 1), np.float32)
    state["conv2.0.weight"] = np.zeros((512, 64, 1, 1), np.float32)
    with pytest.raises(ConversionError) as info:
        convert_mfn.convert(state, "doctored.pt", verify_forward=False)
    message = str(info.value)
    assert "doctored.pt" in message and "foamliu" in message
    assert "features.3.conv.1.1.running_var" in message
    assert "unused checkpoint key: features.99.conv.0.0.weight" in message
    assert "conv2.0.weight (shape (512, 64, 1, 1), expected (512, 128, 1, 1))" in message
    assert "3 problem(s)" in message


def test_wrong_architecture_is_refused():
    pfld = load_checkpoint(require_shared("weights", "pfld_random_init.pth.tar"))
    assert not convert_mfn.matches(pfld)
    with pytest.raises(ConversionError, match="not a MobileFaceNet checkpoint"):
        convert_mfn.convert(pfld, "pfld.pth.tar", verify_forward=False)
    retina = load_checkpoint(require_shared("weights", "retinaface_mnet025.pth"))
    assert not convert_mfn.matches(retina)
    with pytest.raises(ConversionError, match="known layout") as info:
        convert_mfn.convert(retina, "retinaface.pth", verify_forward=False)
    assert "gdconv.depthwise.weight" in str(info.value)  # it says what was expected


def test_insightface_layout_missing_bn1d_is_reported():
    state = dict(extract_state_dict(checkpoint("insightface")))
    for key in ("bn.weight", "bn.running_mean"):
        del state[key]
    with pytest.raises(ConversionError) as info:
        convert_mfn.convert(state, "x.pth", verify_forward=False)
    assert "bn.weight" in str(info.value) and "bn.running_mean" in str(info.value)


@pytest.mark.parametrize("variant", ["foamliu", "xiaoccer", "insightface"])
def test_presets_init_without_compute(variant):
    cfg = MobileFaceNetConfig.preset(variant)
    x = jax.ShapeDtypeStruct((2, *cfg.input_size, 3), jnp.float32)
    variables = jax.eval_shape(MobileFaceNet(cfg).init, jax.random.PRNGKey(0), x)
    out, inter = jax.eval_shape(MobileFaceNet(cfg).apply, variables, x)
    assert out.shape == (2, cfg.embedding_size)
    assert inter["features"].shape == (2, *cfg.gdc_kernel, 512)
    assert MobileFaceNetConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_config_validation():
    with pytest.raises(ValueError, match="multiples of 16"):
        MobileFaceNetConfig.foamliu(input_size=(100, 100))
    with pytest.raises(ValueError, match="variant"):
        MobileFaceNetConfig(variant="arcface")
    with pytest.raises(ValueError, match="unknown MobileFaceNetConfig fields"):
        MobileFaceNetConfig.from_dict({"variant": "foamliu", "depth": 3})
    with pytest.raises(ValueError, match=r"expects \(N, 112, 96, 3\)"):
        cfg = MobileFaceNetConfig.xiaoccer()
        jax.eval_shape(
            MobileFaceNet(cfg).init,
            jax.random.PRNGKey(0),
            jax.ShapeDtypeStruct((1, 112, 112, 3), jnp.float32),
        )


def test_l2_normalize_keeps_zero_vectors():
    x = jnp.array([[3.0, 4.0], [0.0, 0.0]])
    np.testing.assert_allclose(np.asarray(l2_normalize(x)), [[0.6, 0.8], [0.0, 0.0]])


def test_bucket_size():
    assert [bucket_size(n) for n in (1, 2, 8, 9, 33, 128, 129, 300)] == [
        1,
        8,
        8,
        32,
        128,
        128,
        256,
        384,
    ]


@pytest.fixture(scope="module")
def weights_dir(tmp_path_factory, converted):
    """A weights directory with the xiaoccer recogniser (the CLI conversion path is tested in
    test_recognition_cli.py)."""
    from jaxface.weights import save_model
    from weights_convert.common import sha256_of

    folder = tmp_path_factory.mktemp("weights")
    ckpt, _, name = VARIANTS["xiaoccer"]
    params, cfg, meta = converted("xiaoccer")
    meta = {
        **meta,
        "source_checkpoint": ckpt,
        "source_sha256": sha256_of(require_shared("weights", ckpt)),
    }
    save_model(
        folder,
        name,
        "mobilefacenet",
        jax.tree_util.tree_map(np.asarray, params),
        cfg.to_dict(),
        meta,
    )
    return folder


@pytest.fixture(scope="module")
def recognizer(weights_dir):
    return Recognizer(weights_dir, "mobilefacenet_xiaoccer")


def test_embed_faces_from_frames_matches_opencv_crops(recognizer):
    """The pure pipeline (align to the 112x96 template + preprocess + network + L2) on two 'cameras' of the crowd
    frame equals the network on OpenCV's crops; invalid slots (NaN landmarks) give zeros; varying face counts do not
    retrace."""
    align = np.load(require_shared("fixtures", "align.npz"))
    frame = np.load(require_shared("fixtures", "retinaface_crowd_1024x624.npz"))["image_bgr"]
    rec = recognizer
    step = jax.jit(
        chex.assert_max_traces(n=1)(lambda p, f, l, v: embed_faces(p, f, l, v, config=rec.config))
    )
    reference = rec.embed_aligned(align["crops_112x96_bgr"][:8])
    frames = jnp.asarray(np.stack([frame, frame]))
    for counts in ((8, 3), (5, 0)):
        lm = np.full((2, 8, 5, 2), np.nan, np.float32)
        valid = np.zeros((2, 8), bool)
        for cam, count in enumerate(counts):
            lm[cam, :count] = align["landmarks5"][:count]
            valid[cam, :count] = True
        emb = np.asarray(step(rec.params, frames, jnp.asarray(lm), jnp.asarray(valid)))
        assert emb.shape == (2, 8, 128)
        assert np.all(emb[~valid] == 0)
        np.testing.assert_allclose(np.linalg.norm(emb[valid], axis=1), 1.0, atol=1e-5)
        for cam, count in enumerate(counts):
            if count:
                cos = cosine(emb[cam, :count], reference[:count])
                assert cos.min() > 0.999, cos


def test_compute_prefix_embeds_only_the_faces_and_gives_the_same_bits(recognizer):
    """``compute_prefix`` (the job's gathered faces, packed at the front of a padded bucket) runs only the chunks
    up to the last valid slot: the embeddings of the faces are bit-identical to computing the whole bucket, the
    slots after them are zero, one compiled program serves every face count, and a mask with holes is honoured."""
    align = np.load(require_shared("fixtures", "align.npz"))
    frame = np.load(require_shared("fixtures", "retinaface_crowd_1024x624.npz"))["image_bgr"]
    rec = recognizer
    steps = {
        pref: jax.jit(
            lambda p, f, l, v, pref=pref: embed_faces(
                p, f, l, v, config=rec.config, chunk_size=4, compute_prefix=pref
            )
        )
        for pref in (False, True)
    }
    frames = jnp.asarray(frame[None])
    width = 16
    count_available = len(align["landmarks5"])
    for pattern in ([0, 1, 2], list(range(9)), [0, 5, 6], list(range(min(width, count_available)))):
        lm = np.zeros((1, width, 5, 2), np.float32)
        valid = np.zeros((1, width), bool)
        for j in pattern:
            lm[0, j] = align["landmarks5"][j % count_available]
            valid[0, j] = True
        full, prefix = (
            np.asarray(steps[pref](rec.params, frames, jnp.asarray(lm), jnp.asarray(valid)))
            for pref in (False, True)
        )
        assert np.array_equal(full[valid], prefix[valid]), pattern
        assert np.all(prefix[~valid] == 0) and np.all(full[~valid] == 0)
        np.testing.assert_allclose(np.linalg.norm(prefix[valid], axis=1), 1.0, atol=1e-5)
    assert steps[True]._cache_size() == 1  # the face count is data, not a shape


def test_recognizer_buckets_do_not_recompile(recognizer):
    rec = recognizer
    data = np.load(require_shared("fixtures", "mobilefacenet_xiaoccer.npz"))
    crops = data["crops_bgr"]
    first = rec.embed_aligned(crops[:3])
    compiled = rec._embed_aligned._cache_size()
    again = rec.embed_aligned(crops[:7])  # the same 8-face bucket
    np.testing.assert_allclose(first, again[:3], atol=1e-5)
    assert rec._embed_aligned._cache_size() == compiled
    # a second instance shares the compiled code
    assert Recognizer(rec.weights_dir, rec.name)._embed_aligned is rec._embed_aligned
    np.testing.assert_allclose(cosine(first, data["embedding"][:3]), 1.0, atol=1e-4)
    assert rec.embed_aligned(crops[:0]).shape == (0, 128)
    with pytest.raises(ValueError, match=r"expects aligned crops \(N, 112, 96, 3\)"):
        rec.embed_aligned(np.zeros((2, 112, 112, 3), np.uint8))
    identity = rec.identity
    assert identity["variant"] == "xiaoccer-112x96-128d" and identity["embedding_size"] == 128
    assert identity["weights_sha256"].startswith("e839247c")


def test_a_known_release_keeps_its_own_preprocessing(tmp_path):
    """The y1 file is in the TreB1eN layout (whose code feeds (x - 127.5) / 127.5) but holds InsightFace's MXNet
    model-y1-test2, whose graph feeds (x - 127.5) / 128 (../shared/README.md): the converter recognises the release
    by its sha256 and writes that into model.json; a file of the same layout that is not that release keeps the
    layout's preset."""
    from weights_convert.__main__ import convert_file

    y1 = require_shared("weights", "mobilefacenet_insightface_y1_128d.pth")
    target = convert_file("mobilefacenet", y1, tmp_path, "y1")
    record = json.loads((target / "model.json").read_text())
    assert record["config"]["std_bgr"] == [128.0, 128.0, 128.0]
    assert record["config"]["mean_bgr"] == [127.5, 127.5, 127.5]
    assert "1/128" in record["preprocessing"]
    state = extract_state_dict(load_checkpoint(y1))
    preset = convert_mfn.infer_config(state, "insightface")
    assert preset.std_bgr == (127.5, 127.5, 127.5)  # what the layout alone would give
    other = convert_mfn.for_release("0" * 64, preset.to_dict(), {})
    assert other == (preset.to_dict(), {})

"""Identity network: shapes and 1/8 scale, part maps and masking, identity parsing, the pipeline hook (no recompiles,
vmap over cameras), triplet loss and mining against brute force, training, orbax save/restore and resume."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxface.idnet_train import (
    TrackData,
    TrainConfig,
    TripletBatchSampler,
    hardest_negatives,
    init_train_state,
    latest_checkpoint_step,
    load_track_data,
    main,
    make_train_step,
    mine_negatives,
    pairwise_sq_dists,
    random_similarity,
    restore_checkpoint,
    save_checkpoint,
    save_track_data,
    train,
    transform_boxes,
    triplet_loss,
    validate_track_data,
)
from jaxface.models.idnet import (
    IdentityNet,
    IdNetConfig,
    MixingNet,
    embed_boxes,
    idnet_embed,
    idnet_param_shapes,
    init_idnet,
    load_idnet,
    save_idnet,
)
from jaxface.ops.idparse import parse_identities, parse_identities_cameras
from jaxface.ops.partmaps import (
    FACE_LIMBS,
    LIMBS,
    NUM_PART_MAP_CHANNELS,
    box_mask,
    face_keypoints,
    face_to_body_boxes,
    grid_hw,
    person_mask,
    render_face_part_maps,
)

TINY = IdNetConfig.tiny()


@pytest.fixture(scope="module")
def tiny_params():
    return init_idnet(TINY, jax.random.key(0))


def _leaves_equal(a, b) -> bool:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(
        np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb)
    )


# --- config -----------------------------------------------------------------------------------------------------------


def test_config_validation_lists_all_problems():
    with pytest.raises(ValueError) as err:
        IdNetConfig(res_strides=(2, 2, 2), id_channels=0, part_threshold=1.5)
    msg = str(err.value)
    assert "res_strides" in msg and "id_channels" in msg and "part_threshold" in msg


def test_config_roundtrip_and_from_params(tiny_params):
    cfg = IdNetConfig.from_dict(TINY.to_dict())
    assert cfg == TINY and hash(cfg) == hash(TINY)
    assert IdNetConfig.from_params(tiny_params) == TINY
    thesis = idnet_param_shapes(IdNetConfig.thesis())
    assert IdNetConfig.from_params(thesis) == IdNetConfig.thesis()
    # the thesis mixing input: 128 low-level + 18 parts + 38 PAF channels
    assert thesis["mixing"]["conv_1"]["kernel"].shape == (3, 3, 184, 64)
    assert thesis["mixing"]["identity"]["kernel"].shape == (1, 1, 64, 64)
    with pytest.raises(ValueError, match="unknown fields"):
        IdNetConfig.from_dict({"stem_channels": 16, "bogus": 1})


# --- shapes and scale -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("hw", [(64, 96), (61, 90), (360, 640), (540, 960), (17, 23)])
def test_output_is_one_eighth(hw):
    cfg = IdNetConfig.thesis()
    gh, gw = grid_hw(hw)
    if hw[0] % 8 == 0 and hw[1] % 8 == 0:
        assert (gh, gw) == (hw[0] // 8, hw[1] // 8)
    images = jax.ShapeDtypeStruct((2, *hw, 3), jnp.float32)
    parts = jax.ShapeDtypeStruct((2, gh, gw, 56), jnp.float32)
    params = idnet_param_shapes(cfg)
    out, inter = jax.eval_shape(
        lambda p, x, m: IdentityNet(cfg).apply({"params": p}, x, m), params, images, parts
    )
    assert out.shape == (2, gh, gw, 64)
    assert inter["low_level"].shape == (2, gh, gw, 128)
    assert inter["stem"].shape == (2, hw[0] // 2, hw[1] // 2, 16)
    assert inter["unit_1"].shape[1:] == (-(-(hw[0] // 2) // 2), -(-(hw[1] // 2) // 2), 32)


def test_wrong_part_map_shape_is_reported(tiny_params):
    with pytest.raises(ValueError, match=r"part_maps: expected shape \(1, 8, 8, 56\)"):
        IdentityNet(TINY).apply(
            {"params": tiny_params}, jnp.zeros((1, 64, 64, 3)), jnp.zeros((1, 8, 7, 56))
        )


def test_receptive_scale_impulse_lands_on_its_cell(tiny_params):
    """A change of one pixel moves the identity map around the cell that holds the pixel (1/8 scale, no shift)."""
    h, w = 128, 192
    gh, gw = grid_hw((h, w))
    rng = np.random.default_rng(0)
    base = rng.normal(size=(1, h, w, 3)).astype(np.float32)
    parts = jnp.zeros((1, gh, gw, 56))
    mask = jnp.ones((1, gh, gw, 1))
    apply = jax.jit(lambda x: IdentityNet(TINY).apply({"params": tiny_params}, x, parts, mask)[0])
    ref = apply(base)
    for y, x in [(37, 101), (90, 20)]:
        bumped = base.copy()
        bumped[0, y, x] += 50.0
        delta = np.abs(np.asarray(apply(bumped) - ref)).sum(-1)[0]
        ii, jj = np.meshgrid(np.arange(gh), np.arange(gw), indexing="ij")
        cy, cx = (delta * (ii + 0.5)).sum() / delta.sum(), (delta * (jj + 0.5)).sum() / delta.sum()
        assert abs(cy - y / 8) < 1.0 and abs(cx - x / 8) < 1.0
        assert delta[y // 8, x // 8] > 0


# --- part maps and masking --------------------------------------------------------------------------------------------


def test_person_mask_against_hand_built_part_maps():
    pm = np.zeros((4, 5, NUM_PART_MAP_CHANNELS), np.float32)
    pm[0, 0, 3] = 0.5  # part above 0.1
    pm[1, 1, 17] = 0.09  # part below 0.1: off
    pm[2, 2, 18 + 2 * 4] = 0.06  # limb 4 x-component alone above 0.05
    pm[3, 3, 18 + 2 * 7] = 0.03  # limb 7 (0.03, 0.03): magnitude 0.042 < 0.05, off
    pm[3, 3, 18 + 2 * 7 + 1] = 0.03
    pm[0, 4, 18 + 2 * 2] = 0.04  # (0.04, 0.04) of limb 2: 0.0566 > 0.05, on
    pm[0, 4, 18 + 2 * 2 + 1] = -0.04
    pm[1, 4, 18 + 2 * 5 + 1] = (
        0.04  # two limbs at 0.04 each: the max is taken per limb, not summed: off
    )
    pm[1, 4, 18 + 2 * 6] = 0.04
    expected = np.zeros((4, 5), np.float32)
    expected[0, 0] = expected[2, 2] = expected[0, 4] = 1.0
    got = np.asarray(person_mask(jnp.asarray(pm)))
    assert got.shape == (4, 5, 1)
    np.testing.assert_array_equal(got[..., 0], expected)
    with pytest.raises(ValueError, match="even number of PAF channels"):
        person_mask(jnp.zeros((2, 2, 19)))


def test_mixing_masks_low_level_features(tiny_params):
    rng = np.random.default_rng(1)
    low = jnp.asarray(rng.normal(size=(2, 6, 7, 16)).astype(np.float32))
    pm = np.zeros((2, 6, 7, 56), np.float32)
    pm[0, 1:3, 2:5, 0] = 0.8  # a nose blob in image 0
    pm[1, 4, 6, 18] = 0.3  # a PAF cell in image 1
    pm = jnp.asarray(pm)
    mix = {"params": tiny_params["mixing"]}
    net = MixingNet(TINY)
    out, aux = net.apply(mix, low, pm)
    mask = np.asarray(aux["person_mask"])
    assert mask.sum() == 6 + 1 and mask[0, 1:3, 2:5].all() and mask[1, 4, 6]
    # the computed mask is the thesis rule, and features outside it do not matter
    out_explicit, _ = net.apply(mix, low, pm, jnp.asarray(mask))
    np.testing.assert_array_equal(np.asarray(out), np.asarray(out_explicit))
    noise = jnp.asarray(rng.normal(size=low.shape).astype(np.float32)) * (1.0 - mask)
    out_noisy, _ = net.apply(mix, low + 100.0 * noise, pm)
    np.testing.assert_allclose(np.asarray(out_noisy), np.asarray(out), atol=1e-5)
    # ... while features inside it do
    inside = jnp.asarray(mask) * 1.0
    out_changed, _ = net.apply(mix, low + inside, pm)
    assert np.abs(np.asarray(out_changed - out)).max() > 1e-3


def test_box_mask_cells():
    boxes = jnp.asarray(
        [[0.0, 0.0, 8.0, 8.0], [20.0, 9.0, 21.0, 10.0], [30.0, 30.0, 64.0, 64.0], [0, 0, 64, 64]]
    )
    valid = jnp.asarray([True, True, True, False])
    m = np.asarray(box_mask(boxes, valid, (40, 48), grid_hw((40, 48))))
    expected = np.zeros((5, 6), np.float32)
    expected[0, 0] = 1  # exactly one cell
    expected[1, 2] = 1  # a sub-cell box still gets its cell
    expected[3:, 3:] = 1  # clipped at the border
    np.testing.assert_array_equal(m, expected)


def test_face_part_maps_render_nose_eyes_neck_and_face_limbs():
    image_hw, grid = (160, 160), (20, 20)
    # an upright face: eyes at y=44, nose at y=61, mouth at y=77 (in pixels, off the cell borders); cells are 8 px
    lmk = jnp.asarray([[[66.0, 44.0], [90.0, 44.0], [78.0, 61.0], [70.0, 77.0], [86.0, 77.0]]])
    render = jax.jit(render_face_part_maps, static_argnums=(2, 3))
    pm = np.asarray(render(lmk, jnp.asarray([True]), image_hw, grid))
    kp = np.asarray(face_keypoints(lmk, 2.0))[0]
    np.testing.assert_allclose(
        kp[1], [78.0, 77.0 + 2.0 * 33.0]
    )  # neck 2 eye-to-mouth distances below the mouth
    for channel, (x, y) in zip((0, 1, 14, 15), kp):
        assert np.unravel_index(pm[..., channel].argmax(), grid) == (int(y // 8), int(x // 8))
    others = [c for c in range(18) if c not in (0, 1, 14, 15)]
    assert np.abs(pm[..., others]).max() == 0
    drawn = {18 + 2 * limb + i for limb in FACE_LIMBS for i in (0, 1)}
    assert np.abs(pm[..., [c for c in range(18, 56) if c not in drawn]]).max() == 0
    neck_nose = LIMBS.index((1, 0))
    paf = pm[..., 18 + 2 * neck_nose : 20 + 2 * neck_nose]
    on = np.linalg.norm(paf, axis=-1) > 0
    assert on[12, 9] and on[9, 9] and not on[12, 12]  # along the neck-nose segment, x = 78
    np.testing.assert_allclose(
        paf[on], np.tile([0.0, -1.0], (on.sum(), 1)), atol=1e-6
    )  # pointing up to the nose
    none = render(lmk, jnp.asarray([False]), image_hw, grid)
    assert np.abs(np.asarray(none)).max() == 0


def test_face_to_body_boxes():
    body = np.asarray(
        face_to_body_boxes(jnp.asarray([[10.0, 20.0, 30.0, 44.0]]), width_factor=3, height_factor=7)
    )
    np.testing.assert_allclose(body, [[-10.0, 20.0, 50.0, 20.0 + 7 * 24.0]])


# --- identity parsing -------------------------------------------------------------------------------------------------


def _parse_reference(idmap, boxes, valid, image_hw):
    gh, gw, d = idmap.shape
    sy, sx = gh / image_hw[0], gw / image_hw[1]
    out = np.zeros((len(boxes), d), np.float32)
    for k, (x1, y1, x2, y2) in enumerate(boxes):
        if not valid[k]:
            continue
        c0 = min(max(math.floor(x1 * sx), 0), gw - 1)
        r0 = min(max(math.floor(y1 * sy), 0), gh - 1)
        c1 = min(max(math.ceil(x2 * sx), c0 + 1), gw)
        r1 = min(max(math.ceil(y2 * sy), r0 + 1), gh)
        out[k] = idmap[r0:r1, c0:c1].reshape(-1, d).max(axis=0)
    return out


def _random_boxes(rng, k, h, w):
    xy = rng.uniform([-10, -10], [w, h], size=(k, 2))
    wh = rng.uniform(0.2, 0.6, size=(k, 2)) * [w, h] * rng.choice([0.05, 1.0], size=(k, 1))
    return np.concatenate([xy, xy + wh], axis=1).astype(np.float32)


def test_parse_identities_matches_numpy():
    rng = np.random.default_rng(2)
    h, w = 75, 131
    gh, gw = grid_hw((h, w))
    idmap = rng.normal(size=(gh, gw, 6)).astype(np.float32)
    boxes = _random_boxes(rng, 20, h, w)
    boxes[0] = [-50, -50, -40, -40]  # outside: nearest corner cell
    boxes[1] = [0, 0, w, h]  # the whole frame
    boxes[2] = [33.2, 17.9, 33.3, 18.0]  # smaller than a cell
    valid = rng.uniform(size=20) > 0.3
    valid[:3] = True
    parse = jax.jit(parse_identities, static_argnums=(3,))
    got = np.asarray(parse(jnp.asarray(idmap), jnp.asarray(boxes), jnp.asarray(valid), (h, w)))
    np.testing.assert_array_equal(got, _parse_reference(idmap, boxes, valid, (h, w)))


def test_parse_identities_gradient_hits_the_argmax_cells():
    rng = np.random.default_rng(8)
    h, w = 56, 72
    gh, gw = grid_hw((h, w))
    idmap = rng.normal(size=(gh, gw, 3)).astype(np.float32)
    boxes = _random_boxes(rng, 6, h, w)
    valid = np.asarray([True, True, True, False, True, True])
    grad_fn = jax.jit(
        jax.grad(
            lambda m: parse_identities(m, jnp.asarray(boxes), jnp.asarray(valid), (h, w)).sum()
        )
    )
    grad = np.asarray(grad_fn(jnp.asarray(idmap)))
    expected = np.zeros_like(idmap)
    sy, sx = gh / h, gw / w
    for k, (x1, y1, x2, y2) in enumerate(boxes):
        if not valid[k]:
            continue
        c0 = min(max(math.floor(x1 * sx), 0), gw - 1)
        r0 = min(max(math.floor(y1 * sy), 0), gh - 1)
        c1 = min(max(math.ceil(x2 * sx), c0 + 1), gw)
        r1 = min(max(math.ceil(y2 * sy), r0 + 1), gh)
        for ch in range(3):
            win = idmap[r0:r1, c0:c1, ch]
            i, j = np.unravel_index(win.argmax(), win.shape)
            expected[r0 + i, c0 + j, ch] += 1.0
    np.testing.assert_allclose(grad, expected, atol=1e-6)


def test_parse_cameras_vmap_equals_loop():
    rng = np.random.default_rng(3)
    maps = rng.normal(size=(3, 5, 8, 4)).astype(np.float32)
    boxes = np.stack([_random_boxes(rng, 7, 40, 64) for _ in range(3)])
    valid = rng.uniform(size=(3, 7)) > 0.4
    got = np.asarray(
        parse_identities_cameras(
            jnp.asarray(maps), jnp.asarray(boxes), jnp.asarray(valid), (40, 64)
        )
    )
    for c in range(3):
        np.testing.assert_array_equal(
            got[c], _parse_reference(maps[c], boxes[c], valid[c], (40, 64))
        )


# --- the pipeline hook ------------------------------------------------------------------------------------------------


def _frames(rng, c, h, w):
    return jnp.asarray(rng.integers(0, 256, size=(c, h, w, 3), dtype=np.uint8))


def test_idnet_embed_shapes_norms_and_no_recompile(tiny_params):
    rng = np.random.default_rng(4)
    c, h, w, k = 2, 48, 64, 6
    frames = _frames(rng, c, h, w)
    counted = jax.jit(
        chex.assert_max_traces(n=1)(lambda p, f, b, v: embed_boxes(p, TINY, f, b, v)[0])
    )
    before = idnet_embed._cache_size()
    for n_valid in (0, 1, 4, 6, 3):
        boxes = jnp.asarray(np.stack([_random_boxes(rng, k, h, w) for _ in range(c)]))
        valid = jnp.asarray(np.arange(k)[None, :] < np.asarray([[n_valid], [max(n_valid - 1, 0)]]))
        emb = np.asarray(idnet_embed(tiny_params, TINY, frames, boxes, valid))
        assert emb.shape == (c, k, TINY.id_channels)
        norms = np.linalg.norm(emb, axis=-1)
        np.testing.assert_allclose(norms[np.asarray(valid)], 1.0, atol=1e-5)
        assert np.all(emb[~np.asarray(valid)] == 0)
        np.testing.assert_allclose(
            np.asarray(counted(tiny_params, frames, boxes, valid)), emb, atol=1e-6
        )
    assert idnet_embed._cache_size() - before == 1


def test_idnet_embed_vmap_over_cameras_equals_loop(tiny_params):
    rng = np.random.default_rng(5)
    c, h, w, k = 3, 40, 56, 5
    frames = _frames(rng, c, h, w)
    boxes = jnp.asarray(np.stack([_random_boxes(rng, k, h, w) for _ in range(c)]))
    valid = jnp.asarray(rng.uniform(size=(c, k)) > 0.3)
    lmk = jnp.asarray(rng.uniform(0, 40, size=(c, k, 5, 2)).astype(np.float32))
    # the network as one batch and as a loop over cameras (the CPU default) agree
    batched = idnet_embed(tiny_params, TINY, frames, boxes, valid, camera_loop=False)
    looped = idnet_embed(tiny_params, TINY, frames, boxes, valid, camera_loop=True)
    np.testing.assert_allclose(np.asarray(batched), np.asarray(looped), atol=1e-5)
    for landmarks in (None, lmk):
        together = np.asarray(
            idnet_embed(tiny_params, TINY, frames, boxes, valid, landmarks, camera_loop=True)
        )
        for i in range(c):
            alone = idnet_embed(
                tiny_params,
                TINY,
                frames[i : i + 1],
                boxes[i : i + 1],
                valid[i : i + 1],
                None if landmarks is None else landmarks[i : i + 1],
                camera_loop=True,
            )
            np.testing.assert_allclose(together[i], np.asarray(alone)[0], atol=1e-5)


def test_idnet_embed_landmarks_and_face_boxes(tiny_params):
    rng = np.random.default_rng(6)
    frames = _frames(rng, 1, 96, 96)
    face = jnp.asarray([[[40.0, 10.0, 56.0, 28.0], [0, 0, 1, 1]]])
    valid = jnp.asarray([[True, False]])
    lmk = jnp.asarray(
        [[[[44.0, 16.0], [52.0, 16.0], [48.0, 20.0], [45.0, 24.0], [51.0, 24.0]]] * 2]
    )
    embed = jax.jit(embed_boxes, static_argnums=(1,), static_argnames=("face_boxes",))
    plain = embed(tiny_params, TINY, frames, face, valid)[1]
    with_faces = embed(tiny_params, TINY, frames, face, valid, lmk, face_boxes=True)[1]
    np.testing.assert_allclose(
        np.asarray(with_faces["parse_boxes"])[0, 0], [24.0, 10.0, 72.0, 10.0 + 7 * 18.0]
    )
    # the face source adds part channels and widens the mask beyond the box
    assert (
        np.asarray(plain["part_maps"]).max() == 0
        and np.asarray(with_faces["part_maps"])[..., 0].max() > 0.5
    )
    assert np.asarray(with_faces["person_mask"]).sum() > np.asarray(plain["person_mask"]).sum()


def test_embed_reports_bad_shapes(tiny_params):
    frames = jnp.zeros((2, 32, 32, 3), jnp.uint8)
    with pytest.raises(ValueError, match=r"boxes_xyxy: expected \(C=2, K, 4\)"):
        embed_boxes(tiny_params, TINY, frames, jnp.zeros((3, 4, 4)), jnp.zeros((3, 4), bool))


# --- triplet loss and mining ------------------------------------------------------------------------------------------


def _loss_reference(emb, labels, valid, negative, margin):
    n = len(emb)
    total, count = 0.0, 0
    for a in range(n):
        for p in range(n):
            if a == p or not (valid[a] and valid[p]) or labels[a] != labels[p]:
                continue
            negs = [j for j in range(n) if valid[j] and labels[j] != labels[a]]
            if not negs:
                continue
            d_ap = float(np.sum((emb[a] - emb[p]) ** 2))
            d_an = float(np.sum((emb[a] - emb[negative[a, p]]) ** 2))
            total += max(d_ap - d_an + margin, 0.0)
            count += 1
    return total / max(count, 1), count


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mining_and_loss_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = 10
    emb = rng.normal(size=(n, 3)).astype(np.float32)
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    labels = rng.integers(0, 3, size=n).astype(np.int32)
    valid = rng.uniform(size=n) > 0.15
    d = np.asarray(jax.jit(pairwise_sq_dists)(jnp.asarray(emb)))
    ref_d = ((emb[:, None] - emb[None]) ** 2).sum(-1)
    np.testing.assert_allclose(d, ref_d, atol=1e-6)
    mine = jax.jit(mine_negatives, static_argnums=(4,))
    negative, pair_ok = (
        np.asarray(x)
        for x in mine(
            jnp.asarray(d), jnp.asarray(labels), jnp.asarray(valid), jax.random.key(seed), 3
        )
    )
    for a in range(n):
        negs = sorted(
            (j for j in range(n) if valid[a] and valid[j] and labels[j] != labels[a]),
            key=lambda j: d[a, j],
        )
        worst3 = set(negs[:3])
        for p in range(n):
            expect_pair = a != p and valid[a] and valid[p] and labels[a] == labels[p] and bool(negs)
            assert bool(pair_ok[a, p]) == expect_pair
            if expect_pair:
                assert negative[a, p] in worst3
    loss_fn = jax.jit(triplet_loss, static_argnames=("margin", "num_hardest"))
    loss, metrics = loss_fn(
        jnp.asarray(emb),
        jnp.asarray(labels),
        jnp.asarray(valid),
        jax.random.key(seed),
        margin=0.3,
        num_hardest=3,
    )
    ref, count = _loss_reference(emb, labels, valid, negative, 0.3)
    assert int(metrics["pairs"]) == count
    np.testing.assert_allclose(float(loss), ref, rtol=1e-5, atol=1e-6)
    # with one candidate the mining is deterministic: the single hardest negative
    hardest = jax.jit(hardest_negatives, static_argnums=(3,))
    idx, ok = hardest(jnp.asarray(d), jnp.asarray(labels), jnp.asarray(valid), 1)
    for a in range(n):
        negs = [j for j in range(n) if valid[a] and valid[j] and labels[j] != labels[a]]
        assert bool(np.asarray(ok)[a, 0]) == bool(negs)
        if negs:
            assert d[a, int(np.asarray(idx)[a, 0])] == min(d[a, j] for j in negs)


def test_mining_draws_among_the_worst_three():
    """Over many keys every one of the three hardest negatives is drawn, and nothing else."""
    emb = jnp.asarray([[0.0], [0.1], [1.0], [1.1], [1.2], [1.3], [3.0]])
    labels = jnp.asarray([0, 0, 1, 1, 1, 1, 1])
    valid = jnp.ones(7, bool)
    d = pairwise_sq_dists(emb)
    keys = jax.random.split(jax.random.key(0), 200)
    picks = jax.jit(jax.vmap(lambda k: mine_negatives(d, labels, valid, k, 3)[0][0, 1]))(keys)
    assert set(np.asarray(picks).tolist()) == {2, 3, 4}


# --- training ---------------------------------------------------------------------------------------------------------


def _synthetic_data(num_ids=4, frames_per_id=4, hw=(48, 48)):
    """Each frame shows one person-coloured rectangle (and a grey bystander); identity i has colour i."""
    rng = np.random.default_rng(7)
    colours = rng.integers(30, 226, size=(num_ids, 3))
    frames, rows = [], []
    for i in range(num_ids):
        for _ in range(frames_per_id):
            f = rng.integers(0, 40, size=(*hw, 3)).astype(np.uint8)
            x, y = rng.integers(6, 20, size=2)
            f[y : y + 24, x : x + 12] = colours[i]
            f[2:14, 36:44] = 128
            idx = len(frames)
            frames.append(f)
            rows.append((idx, [x, y, x + 12, y + 24], i, True))
            rows.append((idx, [36, 2, 44, 14], -1, False))
    m = len(rows)
    return TrackData(
        frames=(np.stack(frames),),
        row_group=np.zeros(m, np.int64),
        row_frame=np.asarray([r[0] for r in rows]),
        row_box_xyxy=np.asarray([r[1] for r in rows], np.float32),
        row_identity=np.asarray([r[2] for r in rows]),
        row_anchor_ok=np.asarray([r[3] for r in rows]),
        row_landmarks5=np.zeros((m, 5, 2), np.float32),
        row_has_landmarks=np.zeros(m, bool),
    )


SMALL_TRAIN = TrainConfig(
    learning_rate=3e-3, ids_per_batch=4, samples_per_id=2, window_hw=(32, 32), max_boxes=3
)


def test_sampler_windows():
    data = _synthetic_data()
    sampler = TripletBatchSampler(data, SMALL_TRAIN)
    b = sampler.batch(3)
    assert b["images"].shape == (8, 32, 32, 3) and b["boxes"].shape == (8, 3, 4)
    assert b["valid"][:, 0].all()
    assert np.all(b["boxes"][b["valid"]] >= 0) and np.all(b["boxes"][b["valid"]] <= 32)
    assert sorted(np.unique(b["labels"]).tolist()) == [0, 1, 2, 3]
    again = sampler.batch(3)
    assert all(np.array_equal(b[k], again[k]) for k in b)  # a batch is a function of (seed, index)
    bad = data._replace(row_anchor_ok=np.ones_like(data.row_anchor_ok))
    with pytest.raises(ValueError, match="identity -1"):
        validate_track_data(bad)


def test_track_data_file_roundtrip(tmp_path):
    data = _synthetic_data()
    path = save_track_data(tmp_path / "d.npz", data)
    back = load_track_data(path)
    assert all(
        np.array_equal(x, y)
        for x, y in zip(
            jax.tree_util.tree_leaves(tuple(data)), jax.tree_util.tree_leaves(tuple(back))
        )
    )
    np.savez(tmp_path / "bad.npz", frames_0=data.frames[0])
    with pytest.raises(ValueError, match="missing"):
        load_track_data(tmp_path / "bad.npz")


def test_augmentation_ranges():
    rng = np.random.default_rng(0)
    for _ in range(50):
        m = random_similarity(rng, np.asarray([100.0, 50.0]), (128, 64), 15.0, 0.3, 0.0)
        scale = math.hypot(m[0, 0], m[1, 0])
        angle = math.degrees(math.atan2(m[1, 0], m[0, 0]))
        assert 0.7 <= scale <= 1.3 and abs(angle) <= 15.0
        np.testing.assert_allclose(m[:, :2] @ [100.0, 50.0] + m[:, 2], [31.5, 63.5], atol=1e-9)
    eye = np.asarray([[1.0, 0, 0], [0, 1.0, 0]])
    np.testing.assert_allclose(transform_boxes(eye, np.asarray([[1.0, 2, 3, 4]])), [[1, 2, 3, 4]])


def test_training_step_lowers_the_loss_on_a_fixed_batch():
    data = _synthetic_data()
    batch = TripletBatchSampler(data, SMALL_TRAIN).batch(0)
    state = init_train_state(TINY, SMALL_TRAIN)
    step = make_train_step(TINY, SMALL_TRAIN)
    losses = []
    for _ in range(16):  # each step reports the loss of the params it starts from
        state, metrics = step(state, batch)
        losses.append(float(metrics["loss"]))
    assert int(state.step) == 16 and np.all(np.isfinite(losses))
    assert losses[-1] < 0.7 * losses[0]


def test_checkpoint_restore_gives_identical_params_and_outputs(tmp_path, tiny_params):
    state = init_train_state(TINY, SMALL_TRAIN)
    batch = TripletBatchSampler(_synthetic_data(), SMALL_TRAIN).batch(0)
    state, _ = make_train_step(TINY, SMALL_TRAIN)(state, batch)
    host = jax.device_get(state)
    save_checkpoint(tmp_path / "ckpt", state)
    assert latest_checkpoint_step(tmp_path / "ckpt") == 1
    restored = restore_checkpoint(tmp_path / "ckpt", init_train_state(TINY, SMALL_TRAIN))
    assert _leaves_equal(restored, host)
    assert jax.tree_util.tree_structure(restored) == jax.tree_util.tree_structure(host)
    frames = jnp.asarray(batch["images"][:2])
    boxes, valid = jnp.asarray(batch["boxes"][:2]), jnp.asarray(batch["valid"][:2])
    out_a = idnet_embed(host.params, TINY, frames, boxes, valid)
    out_b = idnet_embed(restored.params, TINY, frames, boxes, valid)
    np.testing.assert_array_equal(np.asarray(out_a), np.asarray(out_b))
    # the inference export
    save_idnet(tmp_path / "export", host.params, TINY, {"note": "test"})
    params, cfg = load_idnet(tmp_path / "export")
    assert cfg == TINY and _leaves_equal(params, host.params)
    np.testing.assert_array_equal(
        np.asarray(idnet_embed(params, cfg, frames, boxes, valid)), np.asarray(out_a)
    )
    with pytest.raises(FileNotFoundError, match="idnet.json"):
        load_idnet(tmp_path / "nothing")


def test_resumed_training_equals_uninterrupted(tmp_path):
    data = _synthetic_data()
    quiet = dict(
        idnet_config=TINY, train_config=SMALL_TRAIN, checkpoint_every=100, log=lambda s: None
    )
    sampler = TripletBatchSampler(data, SMALL_TRAIN)
    step = make_train_step(TINY, SMALL_TRAIN)
    straight = init_train_state(TINY, SMALL_TRAIN)
    for i in range(4):  # the uninterrupted run, in memory
        straight, _ = step(straight, sampler.batch(i))
    straight = jax.device_get(straight)
    train(data, tmp_path / "b", steps=2, **quiet)
    resumed = train(data, tmp_path / "b", steps=4, **quiet)
    assert int(resumed.step) == 4
    assert _leaves_equal(jax.device_get(resumed.params), straight.params)
    assert _leaves_equal(jax.device_get(resumed.opt_state), straight.opt_state)
    params, cfg = load_idnet(tmp_path / "b")  # the run folder's export
    assert cfg == TINY and _leaves_equal(params, straight.params)
    with pytest.raises(ValueError, match="other settings"):
        train(
            data,
            tmp_path / "b",
            steps=5,
            idnet_config=TINY,
            train_config=TrainConfig(ids_per_batch=3, samples_per_id=2, window_hw=(32, 32)),
            log=lambda s: None,
        )


def test_main_reports_a_missing_dataset(tmp_path, capsys):
    assert main(["--dataset", str(tmp_path / "none.npz"), "--out", str(tmp_path / "run")]) == 2
    assert "error:" in capsys.readouterr().err

"""The identity network: a spatial identity map for whole frames, read out per person box.

After the person-following thesis this project follows: a **low-level** sub-network (textures, colours) and a **mixing**
sub-network that combines the low-level features, masked to where people are, with body-part maps, giving a 64-channel
*identity map* at 1/8 of the input resolution. A person's identity vector is the per-channel maximum of the map inside
the person's box (:mod:`jaxface.ops.idparse`), so one whole-frame pass serves any number of people.

Low-level network (thesis configuration, NHWC, no batch normalisation)::

    conv 3x3x16 ReLU, conv 3x3x16 ReLU, max-pool 2x2       -> 1/2,  16 ch
    residual unit  16 -> 32, stride 2                      -> 1/4,  32 ch
    residual unit  32 -> 64, stride 2                      -> 1/8,  64 ch
    residual unit  64 -> 128, stride 1                     -> 1/8, 128 ch

A residual unit is ``relu(conv3x3(relu(conv3x3_s(x))) + conv1x1_s(x))``: two 3x3 convolutions doubling the channels, the
first one subsampling, and a subsampled 1x1 convolution with identity activation on the skip path. The thesis says the
units repeat "until the map is 1/8 of the input with 128 channels"; from 16 channels at 1/2 that takes three doublings
but only two subsamplings, so the last unit keeps the resolution (``res_strides=(2, 2, 1)``; its 1x1 skip still
projects 64 to 128 channels).

Mixing network::

    mask = person_mask(part_maps)           (any thresholded part confidence OR thresholded limb PAF magnitude)
    x = concat(low_level * mask, part_maps)  128 + 18 + 2 x 19 = 184 ch
    conv 3x3x64 ReLU, conv 3x3x64 ReLU, conv 1x1x64 (identity activation)   -> identity map, 1/8, 64 ch

Part maps use the OpenPose COCO layout (:mod:`jaxface.ops.partmaps`). The pipeline hook :func:`idnet_embed` renders
them from face landmarks when given and always ORs a box mask into the person mask.
"""

import dataclasses
import functools
import json
import math
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, UInt8

from jaxface.ops.idparse import parse_identities
from jaxface.ops.partmaps import (
    NUM_LIMBS,
    NUM_PARTS,
    box_mask,
    face_to_body_boxes,
    grid_hw,
    render_face_part_maps,
)
from jaxface.ops.partmaps import person_mask as mask_from_part_maps

IDNET_FORMAT = "jaxface-idnet"
IDNET_FORMAT_VERSION = 1
_PAD3 = ((1, 1), (1, 1))  # explicit padding: never rely on Flax's 'SAME' default (STYLE.md rule 2)
_PAD1 = ((0, 0), (0, 0))


@dataclasses.dataclass(frozen=True)
class IdNetConfig:
    """Identity network architecture and the part-map rendering it was trained with (no training keys).

    Attributes:
        stem_channels: channels of the two 3x3 stem convolutions (thesis: 16).
        res_channels: output channels of each residual unit (thesis: 32, 64, 128).
        res_strides: stride of each residual unit, 1 or 2; with the 2x2 pool their product must be 4, for 1/8 output.
        mix_channels: channels of the mixing network's 3x3 convolutions (thesis: 64, 64).
        id_channels: channels of the identity map (thesis: 64).
        num_parts: part confidence channels in the part maps (OpenPose COCO: 18).
        num_limbs: limbs, each with an (x, y) PAF channel pair (OpenPose COCO: 19).
        part_threshold: person mask where any part confidence exceeds this.
        paf_threshold: ... or where any limb's PAF magnitude exceeds this.
        part_sigma_cells: Gaussian sigma (grid cells) of rendered face parts.
        paf_width_cells: half-width (grid cells) of rendered face limbs.
        neck_offset: neck estimate below the mouth, in eye-to-mouth distances.
        body_width_factor: body box width in face widths, when face boxes are given.
        body_height_factor: body box height in face heights (from the face top), when face boxes are given.
    """

    stem_channels: int = 16
    res_channels: tuple[int, ...] = (32, 64, 128)
    res_strides: tuple[int, ...] = (2, 2, 1)
    mix_channels: tuple[int, ...] = (64, 64)
    id_channels: int = 64
    num_parts: int = NUM_PARTS
    num_limbs: int = NUM_LIMBS
    part_threshold: float = 0.1
    paf_threshold: float = 0.05
    part_sigma_cells: float = 1.0
    paf_width_cells: float = 1.0
    neck_offset: float = 2.0
    body_width_factor: float = 3.0
    body_height_factor: float = 7.0

    def __post_init__(self):
        # Lists from JSON become tuples, so the config stays hashable (it is a static jit argument).
        for name in ("res_channels", "res_strides", "mix_channels"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        problems = []
        for name in ("stem_channels", "id_channels"):
            if int(getattr(self, name)) < 1:
                problems.append(f"{name}: expected >= 1, received {getattr(self, name)}")
        if not self.res_channels or min(self.res_channels) < 1:
            problems.append(
                f"res_channels: expected one or more positive ints, received {self.res_channels}"
            )
        if len(self.res_strides) != len(self.res_channels):
            problems.append(
                f"res_strides: expected {len(self.res_channels)} entries (one per residual unit), "
                f"received {self.res_strides}"
            )
        if any(s not in (1, 2) for s in self.res_strides) or self.res_strides.count(2) != 2:
            problems.append(
                f"res_strides: expected 1s and exactly two 2s (1/8 output), received {self.res_strides}"
            )
        if not self.mix_channels or min(self.mix_channels) < 1:
            problems.append(
                f"mix_channels: expected one or more positive ints, received {self.mix_channels}"
            )
        if self.num_parts < 0 or self.num_limbs < 0 or self.num_parts + self.num_limbs == 0:
            problems.append(
                f"num_parts, num_limbs: expected >= 0 and not both 0, received "
                f"{self.num_parts}, {self.num_limbs}"
            )
        for name in (
            "part_sigma_cells",
            "paf_width_cells",
            "body_width_factor",
            "body_height_factor",
        ):
            if not float(getattr(self, name)) > 0:
                problems.append(f"{name}: expected > 0, received {getattr(self, name)}")
        for name in ("part_threshold", "paf_threshold"):
            if not 0.0 <= float(getattr(self, name)) < 1.0:
                problems.append(f"{name}: expected in [0, 1), received {getattr(self, name)}")
        if problems:
            raise ValueError("invalid IdNetConfig: " + "; ".join(problems))

    @property
    def part_map_channels(self) -> int:
        """Channels of the part-map input: ``num_parts + 2 * num_limbs`` (56 for OpenPose COCO)."""
        return self.num_parts + 2 * self.num_limbs

    @property
    def low_level_channels(self) -> int:
        return self.res_channels[-1]

    @classmethod
    def thesis(cls, **override) -> "IdNetConfig":
        """The thesis configuration: 16 -> 32 -> 64 -> 128 low-level channels, 184 -> 64 -> 64 -> 64 mixing."""
        return cls(**override)

    @classmethod
    def tiny(cls, **override) -> "IdNetConfig":
        """A narrow network with the same structure, for tests and quick experiments."""
        base = dict(stem_channels=4, res_channels=(8, 8, 16), mix_channels=(8,), id_channels=8)
        return cls(**{**base, **override})

    def to_dict(self) -> dict[str, Any]:
        return {
            f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
            for f in dataclasses.fields(self)
        }

    @classmethod
    def from_dict(cls, record: dict[str, Any]) -> "IdNetConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(record) - known)
        if unknown:
            raise ValueError(
                f"IdNetConfig: unknown fields {unknown}; expected a subset of {sorted(known)}"
            )
        return cls(**record)

    @classmethod
    def from_params(cls, params: dict, **override) -> "IdNetConfig":
        """Infer the channel counts from a params tree (thresholds and rendering settings from ``override``)."""
        try:
            low, mix = params["low_level"], params["mixing"]
            units = sorted(
                (k for k in low if k.startswith("unit_")), key=lambda k: int(k.split("_")[1])
            )
            convs = sorted(
                (k for k in mix if k.startswith("conv_")), key=lambda k: int(k.split("_")[1])
            )
            stem = int(low["stem_a"]["kernel"].shape[-1])
            res = tuple(int(low[u]["conv_b"]["kernel"].shape[-1]) for u in units)
            mix_ch = tuple(int(mix[c]["kernel"].shape[-1]) for c in convs)
            idc = int(mix["identity"]["kernel"].shape[-1])
            in_ch = int(mix[convs[0]]["kernel"].shape[-2])
        except (KeyError, IndexError, TypeError) as exc:
            raise ValueError(f"from_params: not an IdentityNet params tree ({exc!r})") from exc
        cfg = cls(
            stem_channels=stem, res_channels=res, mix_channels=mix_ch, id_channels=idc, **override
        )
        if in_ch != cfg.low_level_channels + cfg.part_map_channels:
            raise ValueError(
                f"from_params: mixing input has {in_ch} channels, expected {cfg.low_level_channels} low-level + "
                f"{cfg.part_map_channels} part-map channels"
            )
        return cfg


class ResidualUnit(nn.Module):
    """Two 3x3 convolutions (the first with ``stride``) plus a strided 1x1 projection skip, ReLU after the sum."""

    features: int
    stride: int

    @nn.compact
    def __call__(self, x: Float[Array, "b h w c"]) -> Float[Array, "b h2 w2 f"]:
        s = (self.stride, self.stride)
        y = nn.relu(nn.Conv(self.features, (3, 3), strides=s, padding=_PAD3, name="conv_a")(x))
        y = nn.Conv(self.features, (3, 3), padding=_PAD3, name="conv_b")(y)
        skip = nn.Conv(self.features, (1, 1), strides=s, padding=_PAD1, name="skip")(x)
        return nn.relu(y + skip)


class LowLevelNet(nn.Module):
    """Low-level sub-network: (B, H, W, 3) float image -> (B, gh, gw, res_channels[-1]) features at 1/8."""

    config: IdNetConfig

    @nn.compact
    def __call__(self, images: Float[Array, "b h w 3"]) -> tuple[Float[Array, "b gh gw f"], dict]:
        cfg = self.config
        x = nn.relu(nn.Conv(cfg.stem_channels, (3, 3), padding=_PAD3, name="stem_a")(images))
        x = nn.relu(nn.Conv(cfg.stem_channels, (3, 3), padding=_PAD3, name="stem_b")(x))
        x = nn.max_pool(x, (2, 2), strides=(2, 2), padding="VALID")
        inter = {"stem": x}
        for i, (ch, st) in enumerate(zip(cfg.res_channels, cfg.res_strides), start=1):
            x = ResidualUnit(ch, st, name=f"unit_{i}")(x)
            inter[f"unit_{i}"] = x
        return x, inter


class MixingNet(nn.Module):
    """Mixing sub-network: masked low-level features + part maps -> (B, gh, gw, id_channels) identity map."""

    config: IdNetConfig

    @nn.compact
    def __call__(
        self,
        low_level: Float[Array, "b gh gw f"],
        part_maps: Float[Array, "b gh gw p"],
        person_mask: Float[Array, "b gh gw 1"] | None = None,
    ) -> tuple[Float[Array, "b gh gw d"], dict]:
        cfg = self.config
        if person_mask is None:
            person_mask = mask_from_part_maps(
                part_maps,
                num_parts=cfg.num_parts,
                part_threshold=cfg.part_threshold,
                paf_threshold=cfg.paf_threshold,
            )
        x = jnp.concatenate([low_level * person_mask, part_maps], axis=-1)
        for i, ch in enumerate(cfg.mix_channels, start=1):
            x = nn.relu(nn.Conv(ch, (3, 3), padding=_PAD3, name=f"conv_{i}")(x))
        identity_map = nn.Conv(cfg.id_channels, (1, 1), padding=_PAD1, name="identity")(x)
        return identity_map, {"person_mask": person_mask}


class IdentityNet(nn.Module):
    """Low-level + mixing network: images and part maps -> (identity map at 1/8, intermediates)."""

    config: IdNetConfig

    @nn.compact
    def __call__(
        self,
        images: Float[Array, "b h w 3"],
        part_maps: Float[Array, "b gh gw p"],
        person_mask: Float[Array, "b gh gw 1"] | None = None,
    ) -> tuple[Float[Array, "b gh gw d"], dict]:
        """Args:
            images: (B, H, W, 3) float images, normalised by :func:`preprocess`.
            part_maps: (B, gh, gw, num_parts + 2 num_limbs) with ``(gh, gw) = grid_hw((H, W))``.
            person_mask: optional (B, gh, gw, 1) mask that replaces the one computed from ``part_maps``.

        Returns:
            ``(identity_map (B, gh, gw, id_channels), intermediates)``; intermediates hold ``low_level`` and
            ``person_mask`` and each low-level stage.
        """
        cfg = self.config
        expected = (images.shape[0], *grid_hw(images.shape[1:3]), cfg.part_map_channels)
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images: expected shape (B, H, W, 3), received {images.shape}")
        if tuple(part_maps.shape) != expected:
            raise ValueError(
                f"part_maps: expected shape {expected} for images {images.shape}, "
                f"received {part_maps.shape}"
            )
        if person_mask is not None and tuple(person_mask.shape) != expected[:3] + (1,):
            raise ValueError(
                f"person_mask: expected shape {expected[:3] + (1,)}, received {person_mask.shape}"
            )
        low, inter = LowLevelNet(cfg, name="low_level")(images)
        identity_map, mix_inter = MixingNet(cfg, name="mixing")(low, part_maps, person_mask)
        return identity_map, {**inter, "low_level": low, **mix_inter}


def preprocess(frames_uint8: UInt8[Array, "... 3"]) -> Float[Array, "... 3"]:
    """uint8 frames (any channel order, used consistently; the shipped training used OpenCV's BGR) to float
    ``(x - 127.5) / 128`` in about [-1, 1]."""
    return (frames_uint8.astype(jnp.float32) - 127.5) / 128.0


def idnet_param_shapes(config: IdNetConfig, image_hw: tuple[int, int] = (64, 64)) -> dict:
    """The params tree of ``config`` as ``jax.ShapeDtypeStruct`` leaves (no compute)."""
    h, w = image_hw
    gh, gw = grid_hw((h, w))
    images = jax.ShapeDtypeStruct((1, h, w, 3), jnp.float32)
    part_maps = jax.ShapeDtypeStruct((1, gh, gw, config.part_map_channels), jnp.float32)
    return jax.eval_shape(IdentityNet(config).init, jax.random.key(0), images, part_maps)["params"]


def init_idnet(
    config: IdNetConfig, key: jax.Array | int = 0, image_hw: tuple[int, int] = (64, 64)
) -> dict:
    """Fresh parameters (a plain nested dict of float32 jax arrays) for ``config``; independent of image size.

    The values follow the distributions of Flax's default ``nn.Conv`` initialisers (LeCun normal: truncated to two
    standard deviations, variance 1 / fan_in; zero biases) but are drawn with numpy, seeded from ``key`` (a PRNG key or
    an int): compiling JAX's threefry generator for every kernel shape costs seconds on XLA:CPU.
    """
    abstract = idnet_param_shapes(config, image_hw)
    if isinstance(key, int):
        seed = [key]
    else:
        seed = np.asarray(jax.random.key_data(key)).astype(np.uint64).ravel().tolist()
    rng = np.random.default_rng(seed)
    # Flax's variance_scaling(1, "fan_in", "truncated_normal"): std of a unit normal truncated to [-2, 2].
    truncated_std = 0.87962566103423978

    def draw(path, leaf):
        name = getattr(path[-1], "key", str(path[-1]))
        if name == "bias":
            return jnp.zeros(leaf.shape, jnp.float32)
        fan_in = int(np.prod(leaf.shape[:-1]))
        std = math.sqrt(1.0 / fan_in) / truncated_std
        values = rng.standard_normal(leaf.shape)
        bad = np.abs(values) > 2.0
        while bad.any():
            values[bad] = rng.standard_normal(int(bad.sum()))
            bad = np.abs(values) > 2.0
        return jnp.asarray((values * std).astype(np.float32))

    return jax.tree_util.tree_map_with_path(draw, abstract)


def l2_normalise(x: Float[Array, "... d"], eps: float = 1e-12) -> Float[Array, "... d"]:
    return x * jax.lax.rsqrt(jnp.sum(x * x, axis=-1, keepdims=True) + eps)


def embed_boxes(
    params: dict,
    config: IdNetConfig,
    frames_uint8: UInt8[Array, "c h w 3"],
    boxes_xyxy: Float[Array, "c k 4"],
    valid: Bool[Array, "c k"],
    landmarks5: Float[Array, "c k 5 2"] | None = None,
    landmarks_valid: Bool[Array, "c k"] | None = None,
    *,
    face_boxes: bool = False,
    camera_loop: bool | None = None,
) -> tuple[Float[Array, "c k d"], dict]:
    """Un-jitted body of :func:`idnet_embed` (also the training forward pass); returns ``(embeddings, aux)``.

    ``aux`` holds ``identity_map`` (C, gh, gw, D), ``raw`` (C, K, D) un-normalised vectors, ``person_mask``
    (C, gh, gw, 1), ``part_maps`` (C, gh, gw, 56) and the ``parse_boxes`` (C, K, 4) the vectors were read from.
    ``landmarks_valid`` marks which valid slots have landmarks (default: all of them when landmarks are given).
    ``camera_loop`` (static) runs the network one camera at a time (``lax.map``) instead of as one batch; the default
    (None) loops on CPU, where one frame's activations at a time need 1/C of the memory (a 640x360 frame's stem
    output alone is 15 MB) and side-by-side runs were 0-30 % faster per frame at 4-8 cameras, and batches elsewhere.
    Both give the same values.
    """
    if frames_uint8.ndim != 4 or frames_uint8.shape[-1] != 3:
        raise ValueError(
            f"frames_uint8: expected shape (C, H, W, 3), received {frames_uint8.shape}"
        )
    c, h, w, _ = frames_uint8.shape
    problems = []
    if boxes_xyxy.ndim != 3 or boxes_xyxy.shape[0] != c or boxes_xyxy.shape[2] != 4:
        problems.append(f"boxes_xyxy: expected (C={c}, K, 4), received {boxes_xyxy.shape}")
    elif valid.shape != boxes_xyxy.shape[:2]:
        problems.append(f"valid: expected {boxes_xyxy.shape[:2]}, received {valid.shape}")
    if landmarks5 is not None and landmarks5.shape != (*boxes_xyxy.shape[:2], 5, 2):
        problems.append(
            f"landmarks5: expected {(*boxes_xyxy.shape[:2], 5, 2)}, received {landmarks5.shape}"
        )
    if landmarks_valid is not None and landmarks_valid.shape != valid.shape:
        problems.append(
            f"landmarks_valid: expected {valid.shape}, received {landmarks_valid.shape}"
        )
    if problems:
        raise ValueError("embed_boxes: " + "; ".join(problems))
    image_hw = (h, w)
    grid = grid_hw(image_hw)
    valid = valid.astype(bool)
    boxes_xyxy = boxes_xyxy.astype(jnp.float32)
    if face_boxes:
        parse_boxes = face_to_body_boxes(
            boxes_xyxy,
            width_factor=config.body_width_factor,
            height_factor=config.body_height_factor,
        )
    else:
        parse_boxes = boxes_xyxy
    mask = jax.vmap(box_mask, in_axes=(0, 0, None, None))(parse_boxes, valid, image_hw, grid)[
        ..., None
    ]
    if landmarks5 is None:
        part_maps = jnp.zeros((c, *grid, config.part_map_channels), jnp.float32)
    else:
        if (config.num_parts, config.num_limbs) != (NUM_PARTS, NUM_LIMBS):
            raise ValueError(
                f"landmarks5: the face source renders OpenPose COCO maps ({NUM_PARTS} parts, {NUM_LIMBS} limbs), "
                f"but the config has {config.num_parts} parts and {config.num_limbs} limbs"
            )
        lmk_valid = valid if landmarks_valid is None else valid & landmarks_valid.astype(bool)
        render = functools.partial(
            render_face_part_maps,
            image_hw=image_hw,
            grid=grid,
            sigma_cells=config.part_sigma_cells,
            paf_width_cells=config.paf_width_cells,
            neck_offset=config.neck_offset,
        )
        part_maps = jax.vmap(render)(landmarks5.astype(jnp.float32), lmk_valid)
        from_parts = mask_from_part_maps(
            part_maps,
            num_parts=config.num_parts,
            part_threshold=config.part_threshold,
            paf_threshold=config.paf_threshold,
        )
        mask = jnp.maximum(mask, from_parts)
    if camera_loop is None:
        camera_loop = jax.default_backend() == "cpu"
    net = IdentityNet(config)

    def network(images, maps, masks):
        return net.apply({"params": params}, images, maps, masks)[0]

    images = preprocess(frames_uint8)
    if camera_loop and c > 1:
        identity_map = jax.lax.map(
            lambda a: network(a[0][None], a[1][None], a[2][None])[0], (images, part_maps, mask)
        )
    else:
        identity_map = network(images, part_maps, mask)
    raw = jax.vmap(parse_identities, in_axes=(0, 0, 0, None))(
        identity_map, parse_boxes, valid, image_hw
    )
    embeddings = jnp.where(valid[..., None], l2_normalise(raw), 0.0)
    aux = {
        "identity_map": identity_map,
        "raw": raw,
        "person_mask": mask,
        "part_maps": part_maps,
        "parse_boxes": parse_boxes,
    }
    return embeddings, aux


def idnet_embed(
    params: dict,
    config: IdNetConfig,
    frames_uint8: UInt8[Array, "c h w 3"],
    boxes_xyxy: Float[Array, "c k 4"],
    valid: Bool[Array, "c k"],
    landmarks5: Float[Array, "c k 5 2"] | None = None,
    *,
    face_boxes: bool = False,
    camera_loop: bool | None = None,
) -> Float[Array, "c k d"]:
    """The pipeline hook: L2-normalised identity embeddings for K box slots in each of C frames.

    One whole-frame pass per camera (all cameras in one compiled call), then the per-channel maximum of the identity
    map inside each box. Compiled once per (config, C, H, W, K, landmarks given or not, face_boxes); the
    number of valid boxes only changes ``valid``, never a shape.

    Args:
        params: identity-network params (plain nested dict, e.g. from :func:`load_idnet`).
        config: the :class:`IdNetConfig` the params belong to (static).
        frames_uint8: (C, H, W, 3) uint8 frames, BGR as OpenCV decodes them (the channel order training used).
        boxes_xyxy: (C, K, 4) float boxes ``x1, y1, x2, y2`` in pixels of the frames: person boxes, or face boxes with
            ``face_boxes=True`` (then body boxes are estimated with ``config.body_*_factor`` and used for the mask and
            the read-out).
        valid: (C, K) bool, which slots hold a box.
        landmarks5: optional (C, K, 5, 2) RetinaFace landmarks in pixels; when given, nose, eyes, neck and the face
            limbs' PAFs are rendered as part maps and their mask is ORed with the box mask.
        face_boxes: keyword-only, static; see ``boxes_xyxy``.
        camera_loop: keyword-only, static; None (default) runs the cameras through the network one after another on
            CPU and as one batch elsewhere (see :func:`embed_boxes`).

    Returns:
        (C, K, id_channels) float32 embeddings, unit length for valid slots, zero for invalid ones.
    """
    return embed_boxes(
        params,
        config,
        frames_uint8,
        boxes_xyxy,
        valid,
        landmarks5,
        face_boxes=face_boxes,
        camera_loop=camera_loop,
    )[0]


idnet_embed = jax.jit(
    idnet_embed, static_argnums=(1,), static_argnames=("face_boxes", "camera_loop")
)


def save_idnet(
    path: str | Path, params: dict, config: IdNetConfig, meta: dict | None = None
) -> Path:
    """Export trained params for inference: ``path/idnet.json`` (format, config, meta) and ``path/params`` (orbax).

    An existing export at ``path`` is replaced.
    """
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    path.mkdir(parents=True, exist_ok=True)
    tree = jax.tree_util.tree_map(jnp.asarray, params)
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(path / "params", tree, force=True)
    ckptr.wait_until_finished()
    record = {
        "format": IDNET_FORMAT,
        "format_version": IDNET_FORMAT_VERSION,
        "config": config.to_dict(),
        "meta": meta or {},
    }
    (path / "idnet.json").write_text(json.dumps(record, indent=2, sort_keys=True))
    return path


def load_idnet(path: str | Path) -> tuple[dict, IdNetConfig]:
    """Restore exported identity-network params: ``(params, config)``.

    Args:
        path: a folder written by :func:`save_idnet`, or a training output folder holding one as ``idnet/``
            (``python -m jaxface.idnet_train --out DIR`` exports there).

    Returns:
        params (a nested dict of jax arrays) and the :class:`IdNetConfig` recorded with them.
    """
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    if not (path / "idnet.json").is_file() and (path / "idnet" / "idnet.json").is_file():
        path = path / "idnet"
    meta_path = path / "idnet.json"
    if not meta_path.is_file():
        raise FileNotFoundError(
            f"load_idnet: expected {meta_path} (written by save_idnet or jaxface.idnet_train), found no such file"
        )
    record = json.loads(meta_path.read_text())
    if record.get("format") != IDNET_FORMAT or record.get("format_version") != IDNET_FORMAT_VERSION:
        raise ValueError(
            f"load_idnet: {meta_path} has format {record.get('format')!r} v{record.get('format_version')}, "
            f"expected {IDNET_FORMAT!r} v{IDNET_FORMAT_VERSION}"
        )
    config = IdNetConfig.from_dict(record["config"])
    abstract = idnet_param_shapes(config)
    params = ocp.StandardCheckpointer().restore(path / "params", abstract)
    return params, config

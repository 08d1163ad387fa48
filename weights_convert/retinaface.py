"""biubug6/Pytorch_Retinaface (``cfg_mnet``) state dict -> jaxface RetinaFace params, BatchNorm folded.

The table is explicit: every upstream key is named here, taken once, and anything left over or missing is reported in
one error (see ``weights_convert.common.check_tree``).
"""

import jax
import jax.numpy as jnp
import numpy as np

from jaxface.models.retinaface import RetinaFace, RetinaFaceConfig
from weights_convert.common import (
    ConversionError,
    StateDictReader,
    check_converted_values,
    check_tree,
    conv_kernel,
    fold_bn,
    model_shapes,
    to_float32,
)
from weights_convert.torch_reader import extract_state_dict, is_tensor_dict

KIND = "retinaface"
_SENTINELS = (
    "body.stage1.0.0.weight",
    "fpn.output1.0.weight",
    "ssh1.conv3X3.0.weight",
    "ClassHead.0.conv1x1.weight",
)


def matches(obj) -> bool:
    try:
        state = extract_state_dict(obj)
    except ValueError:
        return False
    return all(k in state for k in _SENTINELS)


def default_name(obj) -> str:
    return KIND


def _conv_bn(reader: StateDictReader, prefix: str, out_ch: int) -> dict | None:
    """``prefix.0`` conv (no bias) + ``prefix.1`` BatchNorm -> {'conv': {'kernel', 'bias'}}."""
    kernel, bias = fold_bn(reader, f"{prefix}.0.weight", f"{prefix}.1", out_ch)
    return {"conv": {"kernel": kernel, "bias": bias}}


def convert_state_dict(state: dict, source: str, config: RetinaFaceConfig) -> dict:
    reader = StateDictReader(state, source)
    body: dict = {}
    stage1 = {"0": _conv_bn(reader, "body.stage1.0", config.stem_channels)}
    stages = {"stage1": stage1, "stage2": {}, "stage3": {}}
    for name, blocks in (
        ("stage1", config.stage1),
        ("stage2", config.stage2),
        ("stage3", config.stage3),
    ):
        offset = 1 if name == "stage1" else 0
        for i, (out_ch, _stride) in enumerate(blocks):
            idx = i + offset
            p = f"body.{name}.{idx}"
            dw_shape = np.shape(state[f"{p}.0.weight"]) if reader.has(f"{p}.0.weight") else ()
            in_ch = int(dw_shape[0]) if len(dw_shape) == 4 else 0
            dw_k, dw_b = fold_bn(reader, f"{p}.0.weight", f"{p}.1", in_ch)
            pw_k, pw_b = fold_bn(reader, f"{p}.3.weight", f"{p}.4", out_ch)
            stages[name][str(idx)] = {
                "dw": {"kernel": dw_k, "bias": dw_b},
                "pw": {"kernel": pw_k, "bias": pw_b},
            }
    body.update(stages)
    c = config.out_channels
    fpn = {
        n: _conv_bn(reader, f"fpn.{n}", c)
        for n in ("output1", "output2", "output3", "merge1", "merge2")
    }
    params = {"body": body, "fpn": fpn}
    branches = {
        "conv3X3": c // 2,
        "conv5X5_1": c // 4,
        "conv5X5_2": c // 4,
        "conv7X7_2": c // 4,
        "conv7x7_3": c // 4,
    }
    for level in (1, 2, 3):
        params[f"ssh{level}"] = {
            n: _conv_bn(reader, f"ssh{level}.{n}", ch) for n, ch in branches.items()
        }
    for head, per in (("BboxHead", 4), ("ClassHead", 2), ("LandmarkHead", 10)):
        for level in range(3):
            w = reader.get(f"{head}.{level}.conv1x1.weight")
            b = reader.get(f"{head}.{level}.conv1x1.bias", (config.num_anchors * per,))
            params[f"{head}_{level}"] = {
                "conv1x1": {"kernel": None if w is None else conv_kernel(w), "bias": b}
            }
    expected = model_shapes(KIND, config)
    check_tree(source, "RetinaFace MobileNet-0.25 (cfg_mnet)", params, reader, expected)
    return to_float32(params)


def convert(obj, source: str):
    if not is_tensor_dict(obj) and not isinstance(obj, dict):
        raise ConversionError(f"{source}: expected a state dict, got {type(obj).__name__}")
    config = RetinaFaceConfig.mobilenet025()
    try:
        state = extract_state_dict(obj)
    except ValueError as exc:
        raise ConversionError(f"{source}: not a RetinaFace state dict ({exc})") from exc
    params = convert_state_dict(state, source, config)
    check_converted_values(params, source, "RetinaFace")
    # prove the converted params run: a forward pass on a fixed input gives finite outputs
    forward = jax.jit(lambda p, x: RetinaFace(config).apply({"params": p}, x)[0])
    heads = forward(params, jnp.zeros((1, 64, 64, 3), jnp.float32))
    if not all(bool(jnp.isfinite(v).all()) for v in heads.values()):
        raise ConversionError(f"{source}: converted RetinaFace produces non-finite outputs")
    return params, config.to_dict(), {"architecture": "retinaface_mnet025 (biubug6 cfg_mnet)"}

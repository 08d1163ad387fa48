"""FaceDetector splits its frames over several host CPU devices when the process has them, with the same results."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
from conftest import require_shared

from jaxface.detector import host_frame_sharding

SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    import numpy as np
    from jaxface.detector import DetectorConfig, FaceDetector, detect_faces, host_frame_sharding

    weights, fixture = sys.argv[1], sys.argv[2]
    img = np.load(fixture)["image_bgr"]
    det = FaceDetector(weights, config=DetectorConfig(min_score=0.3), batch_size=4)
    frames = np.stack([img, img[:, ::-1], img[::-1], img])
    sizes = np.tile(np.array([img.shape[:2]], np.int32), (4, 1))
    sharding = host_frame_sharding(4)
    split = det.detect_arrays(frames, sizes)
    plain = detect_faces(det.params, frames, sizes, np.float32(0.3), np.float32(0.4),
                         model_config=det.model_config, pre_nms_topk=det.config.pre_nms_topk,
                         max_faces=det.config.max_faces)
    split_devices = sorted(d.id for d in split.boxes.sharding.device_set)
    split, plain = jax.device_get(split), jax.device_get(plain)
    print(json.dumps({
        "devices": len(jax.devices()),
        "sharded": sharding is not None,
        "split_devices": split_devices,
        "faces": plain.valid.sum(axis=1).tolist(),
        "same_valid": bool((split.valid == plain.valid).all()),
        "box_diff": float(np.abs(split.boxes - plain.boxes)[plain.valid].max(initial=0.0)),
        "score_diff": float(np.abs(split.scores - plain.scores).max()),
    }))
    """
)


def test_one_device_means_no_sharding():
    assert host_frame_sharding(4) is None  # the test process has one CPU device


def test_frames_split_over_two_host_devices_give_the_same_detections(weights_dir, tmp_path):
    fixture = require_shared("fixtures", "retinaface_hamilton_f100_640x360.npz")
    script = tmp_path / "split.py"
    script.write_text(SCRIPT)
    env = {**os.environ, "JAX_NUM_CPU_DEVICES": "2", "JAX_PLATFORMS": "cpu"}
    out = subprocess.run(
        [sys.executable, str(script), str(weights_dir), str(fixture)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["devices"] == 2 and r["sharded"] and r["split_devices"] == [0, 1], r
    assert min(r["faces"]) >= 1, r
    assert r["same_valid"], r
    assert r["box_diff"] < 1e-3 and r["score_diff"] < 1e-5, r
    np.testing.assert_equal(len(r["faces"]), 4)

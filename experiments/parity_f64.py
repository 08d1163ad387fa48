"""How accurate each float32 RetinaFace run is: the upstream's golden heads and ours, each against our float64 forward.

    python experiments/parity_f64.py [--weights DIR] [--out parity_f64]

The raw-head parity test (tests/test_retinaface.py) compares two float32 runs, the upstream's (the fixtures) and
ours. Neither is exact; this measures how far each is from a float64 forward of the same converted weights, per
fixture and head, so that the test's tolerance is the sum of two measured float32 errors, not a guess. Machine
dependent: XLA:CPU's kernels (AVX2 vs AVX-512) round differently.
"""

import argparse
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from _bench_common import machine, write_results  # noqa: E402

from jaxface._shared import shared_path  # noqa: E402
from jaxface.detector import FaceDetector  # noqa: E402
from jaxface.models.retinaface import RetinaFace  # noqa: E402

FIXTURES = (
    "hamilton_f100_640x360",
    "crowd_1024x624",
    "obama_biden_1000x714",
    "group_odd_357x533",
    "noise_240x320",
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None, help="converted weights (default: $JAXFACE_WEIGHTS)")
    ap.add_argument("--out", default="parity_f64")
    args = ap.parse_args(argv)
    det = FaceDetector(args.weights, "retinaface")
    forward = jax.jit(lambda p, x: RetinaFace(det.model_config).apply({"params": p}, x)[0])
    p64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), det.params)
    p32 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), det.params)
    rows = []
    for name in FIXTURES:
        path = shared_path("fixtures", f"retinaface_{name}.npz")
        if path is None:
            print(f"skipped {name}: fixture not found", file=sys.stderr)
            continue
        d = np.load(path)
        img = d["image_bgr"].astype(np.float64) - np.asarray(det.model_config.mean_bgr, np.float64)
        h64 = forward(p64, img[None])
        h32 = forward(p32, img[None].astype(np.float32))
        for key in ("loc", "conf", "landms"):
            exact = np.asarray(h64[key][0])
            ours = np.asarray(h32[key][0], np.float64)
            row = {
                "fixture": name,
                "head": key,
                "upstream_f32_vs_f64": float(np.abs(d[key] - exact).max()),
                "ours_f32_vs_f64": float(np.abs(ours - exact).max()),
                "ours_vs_upstream": float(np.abs(ours - d[key]).max()),
            }
            rows.append(row)
            print(
                f"{name:24s} {key:6s} upstream {row['upstream_f32_vs_f64']:.2e}  ours "
                f"{row['ours_f32_vs_f64']:.2e}  ours vs upstream {row['ours_vs_upstream']:.2e}"
            )
    print(f"wrote {write_results(args.out, {'machine': machine(), 'rows': rows})}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The two networks at this machine's speed: formulations of the same RetinaFace / MobileFaceNet side by side.

    python -m experiments.bench_networks [--weights DIR] [--rounds 25] [--batch 4] [--faces 128]
        [--what detector recognizer devices malloc] [--out experiments/results/bench_networks.json]

Every variant computes the same function with the same params (their outputs are compared to the first variant's
and the largest difference is recorded). All variants of one table are compiled first, then called in round-robin
order for ``--rounds`` rounds in ONE process, so machine load hits them alike; per variant the median and the minimum
wall time per call and the median process CPU time per call (both cores together) are reported, with the ratio to
the first variant. The 1-minute load average is recorded before and after each table.

Tables:
  detector    RetinaFace network only, 640x360 frames at ``--batch``: the pre-speed-work convolutions (legacy:
              1x1 as lax.conv, RGB stem as lax.conv), each change alone, the new default, with and without the
              border masking (docs/speed.md), and frames run one after another inside the jit (lax.map);
              plus the whole detect_faces step (network + decoding + top-k + NMS), legacy vs new.
  recognizer  MobileFaceNet (foamliu) on ``--faces`` aligned crops: legacy vs new stem, chunk sizes.
  devices     the detector network with the batch split over 2 XLA host devices (jax.sharding) against one
              device, in a worker started with --xla_force_host_platform_device_count=2.
  malloc      the new detector network in workers with and without the glibc malloc settings of
              ENGINEERING.md section 1, alternating processes.
"""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from experiments._common import MALLOC_ENV, alternate, machine, median, write_results


def _table(fns: dict, rounds: int, per: int, unit: str, outputs: dict) -> dict:
    load0 = os.getloadavg()[0]
    t = alternate(fns, rounds)
    load1 = os.getloadavg()[0]
    first = next(iter(fns))
    rows = []
    base = median(t["wall"][first])
    base_min = min(t["wall"][first])
    for k in fns:
        med, mn = median(t["wall"][k]), min(t["wall"][k])
        rows.append(
            {
                "variant": k,
                f"median_ms_per_{unit}": round(1000 * med / per, 3),
                f"min_ms_per_{unit}": round(1000 * mn / per, 3),
                f"median_cpu_ms_per_{unit}": round(1000 * median(t["cpu"][k]) / per, 3),
                f"{unit}s_per_s_median": round(per / med, 1),
                "speed_vs_first_median": round(base / med, 3),
                "speed_vs_first_min": round(base_min / mn, 3),
                "max_abs_diff_vs_first": outputs.get(k),
            }
        )
        r = rows[-1]
        print(
            f"  {k:34s} median {r[f'median_ms_per_{unit}']:8.2f} ms/{unit}  min {r[f'min_ms_per_{unit}']:8.2f}"
            f"  cpu {r[f'median_cpu_ms_per_{unit}']:8.2f}  x{r['speed_vs_first_median']:.2f} (min x"
            f"{r['speed_vs_first_min']:.2f})  diff {r['max_abs_diff_vs_first']}",
            flush=True,
        )
    return {"rounds": rounds, "load_avg_1m_before": load0, "load_avg_1m_after": load1, "rows": rows}


def _max_diff(a, b) -> float:
    import jax
    import numpy as np

    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    diffs = [np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)) for x, y in zip(la, lb)]
    return float(max(d.max() for d in diffs if d.size))


def _frames(batch: int, h: int, w: int):
    import cv2
    import numpy as np

    from experiments._common import hamilton_frames

    frames = [cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in hamilton_frames(batch)]
    rng = np.random.default_rng(0)
    while len(frames) < batch:
        frames.append(rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    return np.stack(frames)


def _detector_network_fns(params, cfg, x, hw, variants):
    """Compiled RetinaFace applies: name -> (impl, masked, mapped)."""
    import jax

    from jaxface.models.retinaface import RetinaFace

    fns, outs = {}, {}
    for name, (impl, masked, mapped) in variants.items():
        model = RetinaFace(cfg, impl)

        def net(p, x, hw, model=model, masked=masked):
            return model.apply({"params": p}, x, valid_hw=hw if masked else None)[0]

        if mapped:  # one frame after another inside the compiled function (cache-sized activations)

            def fn(p, x, hw, net=net):
                out = jax.lax.map(lambda a: net(p, a[0][None], a[1][None]), (x, hw))
                return jax.tree_util.tree_map(lambda v: v[:, 0], out)
        else:
            fn = net
        compiled = jax.jit(fn).lower(params, x, hw).compile()
        fns[name] = lambda c=compiled: c(params, x, hw)
        outs[name] = fns[name]()
    first = next(iter(outs))
    return fns, {k: _max_diff(outs[first], v) for k, v in outs.items()}


def detector_table(args) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxface.detector import FaceDetector, detect_faces
    from jaxface.ops.conv import ConvImpl

    det = FaceDetector(args.weights, batch_size=args.batch)
    h, w = args.height, args.width
    frames = _frames(args.batch, h, w)
    x = jnp.asarray(frames.astype(np.float32) - np.asarray(det.model_config.mean_bgr, np.float32))
    hw = jnp.asarray(np.tile([[h, w]], (args.batch, 1)).astype(np.int32))
    legacy, new = ConvImpl.legacy(), ConvImpl()
    variants = {
        "legacy (before)": (legacy, False, False),
        "legacy + border mask": (legacy, True, False),
        "1x1 as einsum only": (ConvImpl(pointwise="einsum", narrow="conv"), False, False),
        "RGB stem as shift-add only": (ConvImpl(pointwise="conv", narrow="shift"), False, False),
        "new": (new, False, False),
        "new + border mask (default)": (new, True, False),
        "new + border mask, frames mapped": (new, True, True),
    }
    print(f"detector network, {args.batch} x {w}x{h}", flush=True)
    fns, diffs = _detector_network_fns(det.params, det.model_config, x, hw, variants)
    network = _table(fns, args.rounds, args.batch, "frame", diffs)

    frames_j = jnp.asarray(frames)
    kw = dict(model_config=det.model_config, pre_nms_topk=512, max_faces=64)
    step = {}
    outs = {}
    for name, impl in (("detect_faces legacy convs", legacy), ("detect_faces new (default)", new)):
        c = jax.jit(lambda p, f, s, impl=impl: detect_faces(p, f, s, 0.5, 0.4, impl=impl, **kw))
        compiled = c.lower(det.params, frames_j, hw).compile()
        step[name] = lambda c=compiled: c(det.params, frames_j, hw)
        outs[name] = step[name]()
    first = next(iter(outs))
    print("whole detect_faces step", flush=True)
    whole = _table(
        step,
        args.rounds,
        args.batch,
        "frame",
        {k: _max_diff(outs[first], v) for k, v in outs.items()},
    )
    return {"batch": args.batch, "size": f"{w}x{h}", "network": network, "detect_faces": whole}


def recognizer_table(args) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxface._shared import shared_path
    from jaxface.models.mobilefacenet import MobileFaceNet, l2_normalize, preprocess
    from jaxface.ops.conv import ConvImpl
    from jaxface.recognizer import Recognizer

    rec = Recognizer(args.weights, "mobilefacenet")
    crops = np.load(shared_path("fixtures", "mobilefacenet_foamliu.npz"))
    # the fixture's model input is RGB-normalised NCHW; the benchmark feeds uint8 BGR crops as the library does
    x_nchw = crops["input_nchw"]
    mean = np.asarray(rec.config.mean_bgr[::-1], np.float32)
    std = np.asarray(rec.config.std_bgr[::-1], np.float32)
    rgb = x_nchw.transpose(0, 2, 3, 1) * std + mean
    bgr = np.clip(np.round(rgb[..., ::-1]), 0, 255).astype(np.uint8)
    batch = jnp.asarray(np.resize(bgr, (args.faces, *bgr.shape[1:])))

    def make(impl, chunk):
        model = MobileFaceNet(rec.config, impl)

        def fn(p, crops):
            x = preprocess(crops, rec.config)
            apply = lambda b: model.apply({"params": p}, b)[0]  # noqa: E731
            if chunk is None:
                return l2_normalize(apply(x))
            chunks = x.reshape(-1, chunk, *x.shape[1:])
            return l2_normalize(jax.lax.map(apply, chunks).reshape(x.shape[0], -1))

        compiled = jax.jit(fn).lower(rec.params, batch).compile()
        return lambda: compiled(rec.params, batch)

    variants = {
        "legacy stem, chunk 4 (before)": (ConvImpl.legacy(), 4),
        "new stem, chunk 4 (default)": (ConvImpl(), 4),
        "new stem, chunk 8": (ConvImpl(), 8),
        "new stem, chunk 16": (ConvImpl(), 16),
        "new stem, one batch": (ConvImpl(), None),
    }
    fns = {k: make(*v) for k, v in variants.items()}
    outs = {k: f() for k, f in fns.items()}
    first = next(iter(outs))
    print(f"MobileFaceNet foamliu, {args.faces} faces", flush=True)
    t = _table(
        fns,
        args.rounds,
        args.faces,
        "face",
        {k: _max_diff(outs[first], v) for k, v in outs.items()},
    )
    return {"faces": args.faces, **t}


def devices_table(args) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from jaxface.detector import FaceDetector
    from jaxface.models.retinaface import RetinaFace

    devices = jax.devices()
    det = FaceDetector(args.weights, batch_size=args.batch)
    h, w = args.height, args.width
    frames = _frames(args.batch, h, w)
    x = jnp.asarray(frames.astype(np.float32) - np.asarray(det.model_config.mean_bgr, np.float32))
    hw = jnp.asarray(np.tile([[h, w]], (args.batch, 1)).astype(np.int32))
    model = RetinaFace(det.model_config)

    def net(p, x, hw):
        return model.apply({"params": p}, x, valid_hw=hw)[0]

    one = jax.jit(net).lower(det.params, x, hw).compile()
    mesh = Mesh(np.array(devices[:2]), ("b",))
    split = NamedSharding(mesh, PartitionSpec("b"))
    rep = NamedSharding(mesh, PartitionSpec())
    params2 = jax.device_put(det.params, rep)
    x2, hw2 = jax.device_put(x, split), jax.device_put(hw, split)
    two = jax.jit(net, in_shardings=(rep, split, split)).lower(params2, x2, hw2).compile()
    fns = {
        "one device": lambda: one(det.params, x, hw),
        "batch split over 2 host devices": lambda: two(params2, x2, hw2),
    }
    outs = {k: f() for k, f in fns.items()}
    print(f"detector network on {len(devices)} host devices", flush=True)
    t = _table(
        fns,
        args.rounds,
        args.batch,
        "frame",
        {k: _max_diff(outs["one device"], v) for k, v in outs.items()},
    )
    return {"devices": [str(d) for d in devices], **t}


def _worker(table: str, args, env: dict) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "experiments.bench_networks",
        "--worker",
        table,
        "--rounds",
        str(args.rounds),
    ]
    cmd += ["--batch", str(args.batch), "--weights", str(args.weights), "--faces", str(args.faces)]
    cmd += ["--height", str(args.height), "--width", str(args.width)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"worker {table} failed:\n{out.stderr[-3000:]}")
    print(out.stdout.strip().rsplit("\n", 1)[0], flush=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def malloc_table(args) -> dict:
    """Processes with and without the malloc settings, alternating (an environment is per process)."""
    base = {k: v for k, v in os.environ.items() if k not in MALLOC_ENV}
    runs = []
    for i in range(args.malloc_pairs):
        for label, env in (("malloc env", {**base, **MALLOC_ENV}), ("glibc defaults", base)):
            print(f"malloc pair {i + 1}: {label}", flush=True)
            r = _worker("net_only", args, env)
            runs.append({"env": label, **r})
    return {"runs": runs}


def net_only_table(args) -> dict:
    import jax.numpy as jnp
    import numpy as np

    from jaxface.detector import FaceDetector
    from jaxface.ops.conv import ConvImpl

    det = FaceDetector(args.weights, batch_size=args.batch)
    h, w = args.height, args.width
    frames = _frames(args.batch, h, w)
    x = jnp.asarray(frames.astype(np.float32) - np.asarray(det.model_config.mean_bgr, np.float32))
    hw = jnp.asarray(np.tile([[h, w]], (args.batch, 1)).astype(np.int32))
    fns, diffs = _detector_network_fns(
        det.params, det.model_config, x, hw, {"new + border mask": (ConvImpl(), True, False)}
    )
    return _table(fns, args.rounds, args.batch, "frame", diffs)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--weights", type=Path, default=None, help="weights directory")
    p.add_argument("--rounds", type=int, default=25, help="round-robin rounds per table")
    p.add_argument("--batch", type=int, default=4, help="detector frames per call")
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--faces", type=int, default=128, help="recognizer faces per call")
    p.add_argument("--malloc-pairs", type=int, default=2)
    p.add_argument(
        "--what",
        nargs="+",
        default=["detector", "recognizer", "devices", "malloc"],
        choices=["detector", "recognizer", "devices", "malloc"],
    )
    p.add_argument(
        "--out", type=Path, default=None, help="JSON path (default: results/bench_networks.json)"
    )
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    from jaxface.weights import default_weights_dir

    args.weights = args.weights or default_weights_dir()
    if args.worker:
        table = {
            "detector": detector_table,
            "recognizer": recognizer_table,
            "devices": devices_table,
            "net_only": net_only_table,
        }[args.worker]
        print(json.dumps(table(args)))
        return 0
    payload = {"machine": machine(), "uptime_before": _uptime(), "tables": {}}
    for what in args.what:
        if what in (
            "detector",
            "recognizer",
        ):  # each in its own process, malloc settings as every benchmark
            payload["tables"][what] = _worker(what, args, {**os.environ, **MALLOC_ENV})
        elif what == "devices":
            env = {**os.environ, **MALLOC_ENV}
            flags = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
            payload["tables"]["devices"] = _worker("devices", args, {**env, "XLA_FLAGS": flags})
        elif what == "malloc":
            payload["tables"]["malloc"] = malloc_table(args)
    payload["uptime_after"] = _uptime()
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(payload, indent=2))
        path = args.out
    else:
        path = write_results("bench_networks", payload)
    print(f"wrote {path}")
    return 0


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return ""


if __name__ == "__main__":
    sys.exit(main())

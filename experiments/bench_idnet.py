"""Identity-network speed on this machine: identity-map frames/s for 1, 4 and 8 cameras at 640x360, and training
examples/s.

Reproduce::

    MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=4294967296 \
    python -m experiments.bench_idnet --out experiments/results/bench_idnet.json

Every measurement compiles and warms up first (compile time reported separately), then times ``--repeats`` calls with
``block_until_ready``; the whole sweep runs ``--rounds`` times, interleaved, and the reported time is the median of the
per-round medians (per-round values, min and max are kept: the machines are shared and noisy). Timed:

* ``embed``: the whole pipeline hook :func:`jaxface.models.idnet.idnet_embed` (uint8 frames in, normalisation, box
  mask, network, parsing of K=32 boxes, L2 normalisation), C cameras in one call (on CPU the network loops over the
  cameras inside the jit; ``embed_one_batch`` is the same call with ``camera_loop=False``);
* ``network``: :class:`jaxface.models.idnet.IdentityNet` alone on float input as one batch (the identity map only);
* ``parse``: :func:`jaxface.ops.idparse.parse_identities_cameras` alone;
* ``train_step``: one jitted optimisation step on a fixed batch (P x K windows), and the host-side sampler's batch
  time on synthetic frames (data loading is not overlapped in this measurement).
"""

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from experiments._common import RESULTS


def timeit(fn, repeats: int, warmup: int = 1) -> dict:
    t = time.perf_counter()
    fn()
    compile_s = time.perf_counter() - t
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return {
        "compile_and_first_s": round(compile_s, 3),
        "median_s": float(np.median(times)),
        "min_s": float(np.min(times)),
        "max_s": float(np.max(times)),
        "repeats": repeats,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Identity-network benchmark.")
    p.add_argument("--out", default=str(RESULTS / "bench_idnet.json"), help="result JSON")
    p.add_argument(
        "--cameras", type=int, nargs="+", default=[1, 4, 8], help="camera counts (default 1 4 8)"
    )
    p.add_argument(
        "--hw",
        type=int,
        nargs=2,
        default=[360, 640],
        metavar=("H", "W"),
        help="frame size in pixels (default 360 640)",
    )
    p.add_argument("--boxes", type=int, default=32, help="box slots per camera (default 32)")
    p.add_argument(
        "--repeats", type=int, default=7, help="timed calls per measurement and round (default 7)"
    )
    p.add_argument(
        "--rounds", type=int, default=3, help="interleaved rounds of the whole sweep (default 3)"
    )
    p.add_argument(
        "--train-batch",
        type=int,
        nargs=2,
        default=[12, 4],
        metavar=("P", "K"),
        help="training batch: identities x samples (default 12 4)",
    )
    p.add_argument(
        "--window",
        type=int,
        nargs=2,
        default=[128, 64],
        metavar=("H", "W"),
        help="training window (default 128 64)",
    )
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from jaxface.idnet_train import (
        TrackData,
        TrainConfig,
        TripletBatchSampler,
        init_train_state,
        make_train_step,
    )
    from jaxface.models.idnet import IdentityNet, IdNetConfig, idnet_embed, init_idnet
    from jaxface.ops.idparse import parse_identities_cameras
    from jaxface.ops.partmaps import grid_hw

    cfg = IdNetConfig.thesis()
    params = init_idnet(cfg, jax.random.key(0))
    rng = np.random.default_rng(0)
    h, w = args.hw
    gh, gw = grid_hw((h, w))
    load_before = os.getloadavg()
    # Every measurement is a (name, cameras, call) triple; the sweep runs --rounds times, interleaved, so that a burst
    # of load from other jobs hits all contenders alike.
    net = jax.jit(lambda p_, x, m, k: IdentityNet(cfg).apply({"params": p_}, x, m, k)[0])
    calls = []
    for c in args.cameras:
        frames = jnp.asarray(rng.integers(0, 256, size=(c, h, w, 3), dtype=np.uint8))
        xy = rng.uniform([0, 0], [w - 40, h - 80], size=(c, args.boxes, 2))
        boxes = jnp.asarray(np.concatenate([xy, xy + [30, 70]], -1).astype(np.float32))
        valid = jnp.asarray(rng.uniform(size=(c, args.boxes)) < 0.5)
        images = jnp.asarray(rng.normal(size=(c, h, w, 3)).astype(np.float32))
        parts = jnp.zeros((c, gh, gw, cfg.part_map_channels), jnp.float32)
        mask = jnp.ones((c, gh, gw, 1), jnp.float32)
        idmaps = jnp.asarray(rng.normal(size=(c, gh, gw, cfg.id_channels)).astype(np.float32))
        calls.append(
            ("embed", c, lambda f=frames, b=boxes, v=valid: idnet_embed(params, cfg, f, b, v))
        )
        if (
            c > 1
        ):  # the CPU default loops over cameras inside the jit; the one-batch variant side by side
            calls.append(
                (
                    "embed_one_batch",
                    c,
                    lambda f=frames, b=boxes, v=valid: idnet_embed(
                        params, cfg, f, b, v, camera_loop=False
                    ),
                )
            )
        calls.append(("network", c, lambda x=images, m=parts, k=mask: net(params, x, m, k)))
        calls.append(
            (
                "parse",
                c,
                lambda i=idmaps, b=boxes, v=valid: parse_identities_cameras(i, b, v, (h, w)),
            )
        )
    f240 = jnp.asarray(rng.integers(0, 256, size=(1, 240, 320, 3), dtype=np.uint8))
    b240 = jnp.asarray(
        np.tile(np.asarray([[[100.0, 40.0, 140.0, 200.0]]], np.float32), (1, args.boxes, 1))
    )
    v240 = jnp.ones((1, args.boxes), bool)
    calls.append(("embed_240x320", 1, lambda: idnet_embed(params, cfg, f240, b240, v240)))
    rounds: dict[tuple[str, int], list[dict]] = {}
    for rnd in range(args.rounds):
        for name, c, fn in calls:
            r = timeit(
                lambda fn=fn: fn().block_until_ready(), args.repeats, warmup=1 if rnd == 0 else 0
            )
            rounds.setdefault((name, c), []).append(r)
        print(
            f"round {rnd + 1}: "
            + ", ".join(
                f"{name} x{c} {c / rounds[(name, c)][-1]['median_s']:.1f}/s"
                for name, c, _ in calls
                if name == "embed"
            ),
            flush=True,
        )
    results: dict = {}
    for (name, c), rs in rounds.items():
        medians = [r["median_s"] for r in rs]
        entry = {
            "compile_and_first_s": rs[0]["compile_and_first_s"],
            "round_medians_s": medians,
            "median_s": float(np.median(medians)),
            "min_s": float(min(r["min_s"] for r in rs)),
            "max_s": float(max(r["max_s"] for r in rs)),
            "repeats_per_round": args.repeats,
        }
        entry["frames_per_s"] = c / entry["median_s"]
        entry["frames_per_s_per_round"] = [round(c / m, 2) for m in medians]
        results.setdefault(name, {})[str(c)] = entry
    for c in args.cameras:
        print(
            f"{c} cameras: embed {results['embed'][str(c)]['frames_per_s']:.2f} frames/s "
            f"(rounds {results['embed'][str(c)]['frames_per_s_per_round']}), network "
            f"{results['network'][str(c)]['frames_per_s']:.2f} frames/s, parse "
            f"{results['parse'][str(c)]['median_s'] * 1e3:.2f} ms",
            flush=True,
        )

    # training
    tcfg = TrainConfig(
        ids_per_batch=args.train_batch[0],
        samples_per_id=args.train_batch[1],
        window_hw=tuple(args.window),
    )
    n_ids, per_id = max(16, tcfg.ids_per_batch), 6
    m = n_ids * per_id
    frames = rng.integers(0, 256, size=(m, 270, 480, 3), dtype=np.uint8)
    xy = rng.uniform([20, 20], [400, 150], size=(m, 2))
    data = TrackData(
        frames=(frames,),
        row_group=np.zeros(m, np.int64),
        row_frame=np.arange(m),
        row_box_xyxy=np.concatenate([xy, xy + [25, 80]], -1).astype(np.float32),
        row_identity=np.repeat(np.arange(n_ids), per_id),
        row_anchor_ok=np.ones(m, bool),
        row_landmarks5=np.zeros((m, 5, 2), np.float32),
        row_has_landmarks=np.zeros(m, bool),
    )
    sampler = TripletBatchSampler(data, tcfg)
    batch = sampler.batch(0)
    step = make_train_step(cfg, tcfg)
    holder = {"state": init_train_state(cfg, tcfg)}

    def one_step():
        holder["state"], metrics = step(holder["state"], batch)
        jax.block_until_ready(metrics["loss"])

    r = timeit(one_step, args.repeats)
    r["batch_size"] = tcfg.batch_size
    r["examples_per_s"] = tcfg.batch_size / r["median_s"]
    results["train_step"] = r
    counter = {"i": 1}

    def one_batch():
        sampler.batch(counter["i"])
        counter["i"] += 1

    r = timeit(one_batch, args.repeats)
    r["examples_per_s"] = tcfg.batch_size / r["median_s"]
    results["sampler"] = r
    print(
        f"training: {results['train_step']['examples_per_s']:.1f} examples/s (step), sampler "
        f"{results['sampler']['examples_per_s']:.0f} examples/s",
        flush=True,
    )

    record = {
        "config": cfg.to_dict(),
        "frame_hw": [h, w],
        "boxes_per_camera": args.boxes,
        "train_batch": {
            "P": tcfg.ids_per_batch,
            "K": tcfg.samples_per_id,
            "window_hw": list(tcfg.window_hw),
        },
        "results": results,
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "jax_version": jax.__version__,
        "device": str(jax.devices()[0]),
        "malloc_env": {
            k: os.environ.get(k) for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
        },
        "command": "python -m experiments.bench_idnet "
        + " ".join(argv if argv is not None else sys.argv[1:]),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(record, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

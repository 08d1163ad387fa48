"""Can the embedding overlap the next detection? (issue 13 item 1): the job's two compiled calls, one after the
other against both in flight at once, in one process.

    python experiments/bench_overlap.py --rounds 10
    JAX_NUM_CPU_DEVICES=2 python experiments/bench_overlap.py --rounds 10   # also: the embedding on device 1

Variants, round-robin, medians of wall time per pair of calls (4 x 640x360 hamilton frames through
``detect_track_step``; ``--faces`` faces through the job's gathered embedding call):

* ``sequential``: detect, wait, embed, wait (what the job does today);
* ``overlapped``: dispatch both (JAX dispatches asynchronously), then wait for both;
* ``overlapped, embed on device 1`` (two host devices only): the embedding placed on the second device.

If ``overlapped`` is faster, a runner that dispatches the next step's detection before waiting for this step's
embeddings would hide that much of the embedding cost.
"""

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench_common import hamilton_frames, machine, write_results  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None)
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--faces", type=int, default=8)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxface.job.steps import _embed_gathered
    from jaxface.pipeline import FacePipeline

    pipe = FacePipeline(None, args.weights)
    pipe.shard_cameras = False
    frames = np.stack(hamilton_frames(4))
    sizes = jnp.asarray(np.tile(np.array([[360, 640]], np.int32), (4, 1)))
    valid = jnp.ones(4, bool)
    fd = jnp.asarray(frames)
    det = pipe.detector.detect(list(frames))
    faces = [(c, lm) for c, d in enumerate(det) for lm in d.landmarks]
    n = args.faces
    cams = np.array([faces[j % len(faces)][0] for j in range(n)], np.int32)
    lmk = np.stack([faces[j % len(faces)][1] for j in range(n)])[:, None].astype(np.float32)
    fvalid = np.ones((n, 1), bool)
    rec = pipe.recognizer
    state = pipe.init_state(4)
    devices = jax.local_devices()

    def embed_args(device):
        put = (lambda x: jax.device_put(x, device)) if device is not None else jnp.asarray
        params = rec.params if device is None else jax.device_put(rec.params, device)
        return params, put(fd), put(cams), put(lmk), put(fvalid)

    e0 = embed_args(None)
    e1 = embed_args(devices[1]) if len(devices) > 1 else None

    def embed(a):
        return _embed_gathered(*a, config=rec.config, chunk_size=rec.chunk_size)

    def sequential():
        _, out = pipe._detect_track(fd, sizes, valid, state)
        jax.block_until_ready(out)
        jax.block_until_ready(embed(e0))

    def overlapped(a=e0):
        _, out = pipe._detect_track(fd, sizes, valid, state)
        emb = embed(a)
        jax.block_until_ready((out, emb))

    variants = {"sequential": sequential, "overlapped": overlapped}
    if e1 is not None:
        variants["overlapped, embed on device 1"] = lambda: overlapped(e1)
    for f in variants.values():
        f()
        f()
    times = {k: [] for k in variants}
    cpu = {k: [] for k in variants}
    loads = [os.getloadavg()[0]]
    for _ in range(args.rounds):
        for k, f in variants.items():
            c0, t0 = time.process_time(), time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    loads.append(os.getloadavg()[0])
    base = statistics.median(times["sequential"])
    rows = {}
    for k in variants:
        med = statistics.median(times[k])
        rows[k] = {
            "median_ms": round(1000 * med, 1),
            "min_ms": round(1000 * min(times[k]), 1),
            "cpu_ms": round(1000 * statistics.median(cpu[k]), 1),
            "speedup_vs_sequential": round(base / med, 3),
        }
        print(f"{k:<32} {rows[k]}")
    print(f"devices {len(devices)}, load {loads}")
    if args.out:
        payload = {"machine": machine(), "command": " ".join(sys.argv), "load_avg_1m": loads}
        payload.update({"faces": n, "devices": len(devices), "variants": rows})
        print(f"wrote {write_results(args.out, payload)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

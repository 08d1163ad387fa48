"""Identity with fewer detections (issue 13 item 6): `--detect-every 1/2/3` on the identity evaluation's protocol.

    python experiments/eval_detect_every.py                     # native and 1/3 scale, detect every 1, 2, 3
    python experiments/eval_detect_every.py --scales 1 --detect-every 1 2 --repeats 2

The protocol is exactly ``python -m experiments.identity_eval``'s tracking mode (docs/identity_eval.md: 4 YouTube
Faces clips as 4 cameras, its cached gallery, threshold 0.35, online names of ``FacePipeline`` as users run it),
with only ``PipelineConfig.detect_every`` varied: on the skipped frames the Kalman prediction carries the tracks and
their rows (score -1), which the scoring counts like any other row. Writes
``experiments/results/eval_detect_every.json`` and prints a Markdown table (P / R / F and camera-frames/s, the
median of ``--repeats`` timed runs; the counts are deterministic).
"""

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "experiments"))
from _bench_common import machine, write_results  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None)
    ap.add_argument("--scales", default="1,1/3")
    ap.add_argument("--detect-every", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--threshold", type=float, default=0.35)
    ap.add_argument("--repeats", type=int, default=1, help="timed runs per setting (median)")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--out", default="eval_detect_every")
    args = ap.parse_args(argv)

    from experiments.identity_eval import protocol, scoring
    from experiments.identity_eval.__main__ import open_gallery, parse_scales, scale_label
    from experiments.identity_eval.data import load_clips
    from jaxface.job.config import PipelineConfig

    clips = load_clips()
    models = protocol.Models(args.weights)
    gallery, _ = open_gallery(clips, models, distractors=True, fresh=False, log=print)
    cams = [c.eval_frames(args.max_frames) for c in clips]
    labels = [(c.eval_boxes(len(cam)), c.person) for c, cam in zip(clips, cams)]
    out = {"machine": machine(), "command": " ".join(sys.argv), "settings": []}
    for scale in parse_scales(args.scales):
        frames, back, pipe_scale = protocol.camera_input(cams, scale)
        for k in args.detect_every:
            cfg = PipelineConfig(scale=pipe_scale, threshold=args.threshold, detect_every=k)
            speeds, res, loads = [], None, []
            for _ in range(max(1, args.repeats)):
                loads.append(os.getloadavg()[0])
                res = protocol.run_tracking(models, gallery, frames, cfg, back=back)
                speeds.append(res["report"].get("steady_camera_frames_per_s") or 0.0)
            total = scoring.score_all(labels, res["predictions"])["total"].to_json()
            entry = {
                "scale": scale,
                "label": scale_label(scale),
                "detect_every": k,
                "total": total,
                "steady_camera_frames_per_s": speeds,
                "median_camera_frames_per_s": round(statistics.median(speeds), 1),
                "faces_embedded": res["report"].get("faces_embedded"),
                "load_avg_1m": loads,
            }
            out["settings"].append(entry)
            print(
                f"[{entry['label']}] detect_every={k}: P {total['precision']:.3f} R {total['recall']:.3f} "
                f"F {total['f']:.3f}  {entry['median_camera_frames_per_s']} cf/s "
                f"(load {loads[-1]:.1f}, {time.strftime('%H:%M:%S')})",
                flush=True,
            )
    print("\n| scale | --detect-every | P | R | F | F - F(1) | camera-frames/s |")
    print("|---|---|---|---|---|---|---|")
    for e in out["settings"]:
        base = next(
            (x for x in out["settings"] if x["scale"] == e["scale"] and x["detect_every"] == 1), e
        )
        t = e["total"]
        print(
            f"| {e['label']} | {e['detect_every']} | {t['precision']:.3f} | {t['recall']:.3f} | "
            f"{t['f']:.3f} | {t['f'] - base['total']['f']:+.3f} | {e['median_camera_frames_per_s']} |"
        )
    print(f"wrote {write_results(args.out, out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

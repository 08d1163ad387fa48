"""Markdown summary, JSON and plots of an identity_eval run (plots need matplotlib, the ``report`` extra)."""

import json
from pathlib import Path

# The framework paper on ChokePoint, and the upstream torch pipeline on this protocol (the calibration).
PAPER = {"no tracking": (0.83, 0.79, 0.81), "tracking": (0.96, 0.93, 0.94)}
UPSTREAM = {
    "native": {"per frame": (1.000, 0.998, 0.999), "tracking": (1.000, 0.995, 0.997)},
    "1/3": {"per frame": (0.800, 0.314, 0.451), "tracking": (0.996, 0.459, 0.628)},
}


def _f(v, digits: int = 3) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _row(name: str, t: dict, extra: str = "") -> str:
    lo = t.get("labelled_only", {})
    return (
        f"| {name} | {_f(t['precision'])} | {_f(t['recall'])} | **{_f(t['f'])}** | {_f(t['recognition_rate'])} | "
        f"{t['tp']} | {t['fp_wrong']} + {t['fp_extra']} | {t['fn_missed']} + {t['fn_unknown']} | "
        f"{_f(lo.get('precision'))} / {_f(lo.get('recall'))} / {_f(lo.get('f'))} |{extra}"
    )


HEADER = (
    "| setting | P | R | F | rate | TP | FP wrong + extra | FN missed + unknown | labelled-only P / R / F |{}\n"
    "|---|---|---|---|---|---|---|---|---|{}"
)


def _fps(entry: dict) -> str:
    t = entry.get("timing", {})
    v = t.get("steady_camera_frames_per_s", t.get("camera_frames_per_s"))
    return _f(v, 1) if isinstance(v, (int, float)) else "–"


def markdown(results: dict) -> str:
    lines = [
        "# Identity precision / recall / F with and without tracking (YouTube Faces, 4 clips as 4 cameras)",
        "",
    ]
    lines += [
        "Protocol, definitions and discussion: `docs/identity_eval.md`. Produced by "
        "`python -m experiments.identity_eval`. FP = wrong name on the labelled face + named boxes on "
        "unlabelled faces (*extra*); the labelled-only columns leave the extra ones out, which is how the "
        "upstream calibration counted.",
        "",
    ]
    m = results["machine"]
    lines += [
        f"Machine: {m['cores']} cores, JAX {m['jax']} ({m['backend']}), load average "
        f"{m['load_avg_1m_start']:.1f} -> {m.get('load_avg_1m_end', float('nan')):.1f} (shared machine: "
        f"throughput is indicative), {m['date']}; whole run {results.get('elapsed_s')} s.",
        "",
    ]
    clips = ", ".join(
        f"{c['name']} ({c['eval_frames']} evaluated of {c['frames']}, enrolled frames "
        f"{c['enrol_frames']})"
        for c in results["clips"]
    )
    lines += [
        f"Clips: {clips}. Gallery: {len(results['gallery']['people'])} people, threshold "
        f"{results['threshold']}.",
        "",
    ]

    lines += ["## Main table", "", HEADER.format(" camera-frames/s |", "---|")]
    for s in results["scales"]:
        lines.append(
            _row(
                f"{s['label']}: per frame (no tracking)",
                s["per_frame"]["total"],
                f" {_fps(s['per_frame'])} |",
            )
        )
        lines.append(
            _row(
                f"{s['label']}: tracking (recognize_every=5)",
                s["tracking"]["total"],
                f" {_fps(s['tracking'])} |",
            )
        )
        if "backfill" in s["tracking"]:
            lines.append(
                _row(
                    f"{s['label']}: tracking + backfill [prototype, offline]",
                    s["tracking"]["backfill"],
                    " – |",
                )
            )
        up = UPSTREAM.get(s["label"])
        if up:
            for mode, (p, r, f) in up.items():
                lines.append(
                    f"| {s['label']}: upstream torch, {mode} | {p:.3f} | {r:.3f} | {f:.3f} | | | | | | |"
                )
    for mode, (p, r, f) in PAPER.items():
        lines.append(f"| paper, ChokePoint, {mode} | {p:.2f} | {r:.2f} | {f:.2f} | | | | | | |")
    lines.append("")

    lines += [
        "## Per clip (F; labelled-only F in brackets)",
        "",
        "| scale | clip | faces | per frame | tracking | tracking - per frame |",
        "|---|---|---|---|---|---|",
    ]
    for s in results["scales"]:
        for c, a, b in zip(results["clips"], s["per_frame"]["clips"], s["tracking"]["clips"]):
            d = None if a["f"] is None or b["f"] is None else b["f"] - a["f"]
            lines.append(
                f"| {s['label']} | {c['name']} | {a['faces']} | {_f(a['f'])} ({_f(a['labelled_only']['f'])}) | "
                f"{_f(b['f'])} ({_f(b['labelled_only']['f'])}) | {'–' if d is None else f'{d:+.3f}'} |"
            )
    lines.append("")

    if any("recognize_every_sweep" in s for s in results["scales"]):
        lines += [
            "## recognize_every sweep (tracking)",
            "",
            HEADER.format(" camera-frames/s | faces embedded |", "---|---|"),
        ]
        for s in results["scales"]:
            for e in s.get("recognize_every_sweep", []):
                lines.append(
                    _row(
                        f"{s['label']}: recognize_every={e['recognize_every']}",
                        e["total"],
                        f" {_fps(e)} | {e['timing'].get('faces_embedded')} |",
                    )
                )
        lines.append("")
        lines += [
            "## Threshold sweep",
            "",
            "| scale | threshold | per frame P / R / F | tracking P / R / F |",
            "|---|---|---|---|",
        ]
        for s in results["scales"]:
            pf = {round(e["threshold"], 3): e for e in s.get("per_frame_threshold_sweep", [])}
            for e in s.get("tracking_threshold_sweep", []):
                a = pf.get(round(e["threshold"], 3))
                pa = (
                    "–" if a is None else f"{_f(a['precision'])} / {_f(a['recall'])} / {_f(a['f'])}"
                )
                t = e["total"]
                lines.append(
                    f"| {s['label']} | {e['threshold']:.2f} | {pa} | "
                    f"{_f(t['precision'])} / {_f(t['recall'])} / {_f(t['f'])} |"
                )
        lines.append("")

    lines += ["## Where the labelled faces go (tracking, recognize_every=5)", ""]
    for s in results["scales"]:
        bd = s["breakdown"]
        lines += [
            f"**{s['label']}** ({sum(bd['total'].values())} faces; per-frame similarity to the right person of "
            f"the detected labelled faces: median {_f(bd['true_person_similarity_hist']['median'])}, "
            f"{bd['true_person_similarity_hist']['below_threshold']} of "
            f"{bd['true_person_similarity_hist']['n']} below the threshold)",
            "",
            "| category | " + " | ".join(c["name"] for c in results["clips"]) + " | total |",
            "|---|" + "---|" * (len(results["clips"]) + 1),
        ]
        for key, label in bd["labels"].items():
            lines.append(
                f"| {label} | "
                + " | ".join(str(c[key]) for c in bd["clips"])
                + f" | {bd['total'][key]} |"
            )
        lines.append("")

    for s in results["scales"]:
        if not s.get("variants"):
            continue
        lines += [
            f"## Method variants at {s['label']} (tracking; everything else at the defaults)",
            "",
            "*upsample xN*: the camera frames arrive at this scale and the pipeline's own `scale=N` enlarges "
            "them (`INTER_AREA`); *[proto]*: a prototype of a library change, measured here (not an option).",
            "",
            HEADER.format(" camera-frames/s | F with backfill [proto] |", "---|---|"),
        ]
        for v in s["variants"]:
            bf = v.get("backfill", {}).get("f")
            lines.append(_row(v["name"], v["total"], f" {_fps(v)} | {_f(bf)} |"))
        for e in s.get("per_frame_upsampled", []):
            lines.append(
                _row(
                    f"per frame (no tracking), upsample x{e['upsample']:g} ({e.get('interpolation', 'area')})",
                    e["total"],
                    f" {_fps(e)} | |",
                )
            )
        lines.append("")
        keys = list(s["breakdown"]["labels"])
        lines += [
            "Breakdown per variant (counts of labelled faces):",
            "",
            "| variant | " + " | ".join(keys) + " |",
            "|---|" + "---|" * len(keys),
        ]
        for v in s["variants"]:
            if "breakdown" in v:
                lines.append(
                    f"| {v['name']} | " + " | ".join(str(v["breakdown"][k]) for k in keys) + " |"
                )
        lines.append("")
    rec = results.get("recommended_at_native")
    if rec:
        lines += [
            f"## The best 1/3-scale variant at native ({rec['name']}"
            f"{', without upsampling' if rec.get('upsample_dropped') else ''})",
            "",
            HEADER.format(" camera-frames/s |", "---|"),
            _row(rec["name"], rec["total"], f" {_fps(rec)} |"),
            "",
        ]
    return "\n".join(lines) + "\n"


def make_plots(results: dict, out_dir: Path) -> list[Path]:
    """The PNG plots; [] when matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    out_dir = Path(out_dir)
    written = []
    scales = results["scales"]

    # 1. P/R/F per frame vs tracking, with the upstream calibration and the paper
    fig, axes = plt.subplots(
        1, len(scales) + 1, figsize=(4.2 * (len(scales) + 1), 3.6), sharey=True
    )
    axes = list(axes) if hasattr(axes, "__len__") else [axes]
    width = 0.38
    for ax, s in zip(axes, scales):
        for j, (mode, key) in enumerate((("per frame", "per_frame"), ("tracking", "tracking"))):
            t = s[key]["total"]
            vals = [t["precision"] or 0, t["recall"] or 0, t["f"] or 0]
            ax.bar([i + (j - 0.5) * width for i in range(3)], vals, width, label=f"jaxface {mode}")
            up = UPSTREAM.get(s["label"], {}).get(mode)
            if up:
                ax.scatter(
                    [i + (j - 0.5) * width for i in range(3)],
                    up,
                    marker="_",
                    s=300,
                    color="k",
                    zorder=3,
                    label="upstream torch" if j == 0 else None,
                )
        ax.set_xticks(range(3), ["precision", "recall", "F"])
        ax.set_title(f"YouTube Faces, {s['label']}")
        ax.set_ylim(0, 1.05)
    ax = axes[-1]
    for j, (mode, vals) in enumerate(PAPER.items()):
        ax.bar(
            [i + (j - 0.5) * width for i in range(3)], vals, width, label=f"paper {mode}", alpha=0.6
        )
    ax.set_xticks(range(3), ["precision", "recall", "F"])
    ax.set_title("paper (ChokePoint)")
    for a in axes:
        a.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    written.append(out_dir / "prf_tracking_vs_per_frame.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)

    # 2. F and throughput against recognize_every
    if any(s.get("recognize_every_sweep") for s in scales):
        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        ax2 = ax.twinx()
        for s in scales:
            sw = s.get("recognize_every_sweep", [])
            n = [e["recognize_every"] for e in sw]
            ax.plot(n, [e["total"]["f"] for e in sw], "o-", label=f"F, {s['label']}")
            ax2.plot(
                n,
                [e["timing"].get("steady_camera_frames_per_s") or 0 for e in sw],
                "s--",
                alpha=0.6,
                label=f"camera-frames/s, {s['label']}",
            )
            ax.axhline(
                s["per_frame"]["total"]["f"] or 0,
                ls=":",
                lw=1,
                color=ax.lines[-1].get_color(),
                label=f"F per frame, {s['label']}",
            )
        ax.set_xscale("log", base=2)
        ax.set_xticks(RECOGNIZE_EVERY_TICKS, [str(v) for v in RECOGNIZE_EVERY_TICKS])
        ax.set_xlabel("--recognize-every (frames)")
        ax.set_ylabel("identity F-score")
        ax2.set_ylabel("camera-frames / s (steady)")
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="center right")
        fig.tight_layout()
        written.append(out_dir / "f_and_throughput_vs_recognize_every.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)

    # 3. ROC-style: precision against recall over the gallery threshold
    if any(s.get("tracking_threshold_sweep") for s in scales):
        fig, ax = plt.subplots(figsize=(5.5, 4.2))
        for s in scales:
            pf = s.get("per_frame_threshold_sweep", [])
            tr = s.get("tracking_threshold_sweep", [])
            (line,) = ax.plot(
                [e["recall"] or 0 for e in pf],
                [e["precision"] or 1 for e in pf],
                "-",
                label=f"per frame, {s['label']}",
            )
            ax.plot(
                [e["total"]["recall"] or 0 for e in tr],
                [e["total"]["precision"] or 1 for e in tr],
                "o-",
                color=line.get_color(),
                alpha=0.7,
                label=f"tracking, {s['label']}",
            )
            for e in tr:
                if abs(e["threshold"] - s["threshold"]) < 1e-9:
                    ax.annotate(
                        f"{e['threshold']:.2f}",
                        (e["total"]["recall"], e["total"]["precision"]),
                        fontsize=7,
                    )
            for e in pf:
                if abs(e["threshold"] - s["threshold"]) < 1e-9:
                    ax.plot([e["recall"]], [e["precision"]], "x", color=line.get_color())
        ax.set_xlabel("identity recall")
        ax.set_ylabel("identity precision")
        ax.set_title("over the gallery threshold (x / label: 0.35)")
        ax.set_xlim(0, 1.02)
        ax.set_ylim(0.5, 1.02)
        ax.legend(fontsize=7, loc="lower left")
        fig.tight_layout()
        written.append(out_dir / "threshold_precision_recall.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)

    # 4. where the faces go, baseline per scale and the 1/3-scale variants
    rows = [(f"{s['label']} baseline", s["breakdown"]["total"]) for s in scales]
    for s in scales:
        for v in s.get("variants", []):
            if v["name"] != "baseline" and "breakdown" in v:
                rows.append((f"{s['label']} {v['name']}", v["breakdown"]))
    labels = scales[0]["breakdown"]["labels"]
    fig, ax = plt.subplots(figsize=(13, 0.36 * len(rows) + 1.6))
    left = [0] * len(rows)
    for key in labels:
        text = SHORT_LABELS.get(key, key)
        vals = [r[1][key] for r in rows]
        ax.barh(range(len(rows)), vals, left=left, label=text)
        left = [a + b for a, b in zip(left, vals)]
    ax.set_yticks(range(len(rows)), [r[0] for r in rows], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("labelled faces")
    ax.set_title("what happened to each labelled face (tracking)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    written.append(out_dir / "recall_breakdown.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)

    # 5. how strong the per-frame evidence is
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for s in scales:
        h = s["breakdown"]["true_person_similarity_hist"]
        centres = [(a + b) / 2 for a, b in zip(h["edges"][:-1], h["edges"][1:])]
        ax.step(centres, h["counts"], where="mid", label=f"{s['label']} (n={h['n']})")
    ax.axvline(scales[0]["threshold"], color="k", ls=":", label="threshold")
    ax.set_xlabel("cosine to the right person's best enrolled photo (per frame)")
    ax.set_ylabel("detected labelled faces")
    ax.legend(fontsize=7)
    fig.tight_layout()
    written.append(out_dir / "true_person_similarity.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)
    return written


RECOGNIZE_EVERY_TICKS = (1, 2, 5, 10)
SHORT_LABELS = {
    "tp": "correct",
    "wrong": "wrong name (FP)",
    "not_detected": "FN: not detected at all",
    "low_score": "FN: detected < min_face_score",
    "no_track": "FN: no reported track",
    "box_off": "FN: reported box off the label",
    "unknown_recognisable": "FN: unknown, frame alone right",
    "unknown_weak": "FN: unknown, weak evidence",
}


def write_report(results: dict, out_dir: Path, *, plots: bool = True, log=print) -> list[Path]:
    """results.json, summary.md and (with matplotlib) the PNG plots in ``out_dir``; the paths written."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [out_dir / "results.json", out_dir / "summary.md"]
    written[0].write_text(json.dumps(results, indent=1, default=str))
    written[1].write_text(markdown(results))
    if plots:
        pngs = make_plots(results, out_dir)
        if not pngs:
            log("matplotlib not installed (pip install 'jaxface[report]'): plots skipped")
        written += pngs
    return written

"""The in-process driver of a segmented job (``jaxface track --segment-frames``): plan, run every segment that is
not done yet, one task after another in this process, merge (docs/scale.md). The Ray driver
(:mod:`jaxface.scale.ray_engine`) shares its folder rules and job record: either can ``--resume`` the other's."""

import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

from jaxface._fs import write_text_atomically
from jaxface.job.checkpoint import differences, job_fingerprint, pipeline_metadata
from jaxface.job.loop import check_job_arguments
from jaxface.job.options import RunOptions, no_other_keywords, options_from
from jaxface.rundir import (
    JOB_FILE,
    MANIFEST_FILE,
    SEGMENTS_DIR,
    InputGuard,
    OutputError,
    ResumeError,
    RunFolderError,
    claim_outputs,
    clear_for_force,
    job_names,
    job_paths,
    make_output_folder,
    read_json,
)
from jaxface.scale.segments import (
    DONE_FORMAT,
    SegmentOptions,
    interrupted_report,
    is_done,
    job_alignment,
    merge_segments,
    plan_segments,
    segment_fingerprints,
    write_interrupted_summary,
)
from jaxface.scale.tasks import plan_tasks, run_tasks_in_process
from jaxface.video import camera_names


def job_record(pipe, inputs, names, fps, segment_frames, overlap) -> dict:
    """What a segmented job is (``OUTDIR/.jaxface_segments/job.json``): --resume refuses another job's folder."""
    return json.loads(
        json.dumps(
            {
                "format": DONE_FORMAT,
                "fingerprint": job_fingerprint(pipe, list(inputs), list(names), fps),
                "segment_frames": segment_frames,
                "overlap": overlap,
            }
        )
    )


def _prepare_folder(
    out: Path, names: list[str], record: dict, resume: bool, force: bool, inputs=()
) -> None:
    """Refuse or clear OUTDIR as the job does (a non-empty folder needs --resume or --force; --resume only a
    segmented run of this same job). Nothing that is one of ``inputs`` (or inside an input folder) is written over
    or deleted: such a job is refused before anything changes."""
    guard = InputGuard(inputs)
    # what this job (its segments, merge and batch pass) writes in OUTDIR
    planned_names = job_names(names)
    problem = guard.problem(job_paths(out, planned_names))
    if problem is not None:
        raise OutputError(problem)
    make_output_folder(out)
    entries = sorted(p.name for p in out.iterdir() if p.name != MANIFEST_FILE)
    job_file = out / SEGMENTS_DIR / JOB_FILE
    if resume:
        if not entries:
            claim_outputs(out, planned_names)
            return
        try:
            earlier = read_json(job_file, what="segmented job's record")
        except (OSError, RunFolderError):
            raise ResumeError(
                f"--resume: {out} holds no segmented jaxface run ({SEGMENTS_DIR}/{JOB_FILE} missing or "
                "unreadable); start again with --force, or use another folder"
            ) from None
        problems = differences(earlier, record)
        if problems:
            raise ResumeError(
                f"--resume: {out} holds another job's segments: "
                + "; ".join(problems[:8])
                + ". Resume with the same inputs and options, or start again with --force"
            )
        claim_outputs(out, planned_names)
        return
    if entries:
        if not force:
            listing = ", ".join(entries[:5]) + (
                f" and {len(entries) - 5} more" if len(entries) > 5 else ""
            )
            raise OutputError(
                f"output folder {out} is not empty ({listing}): continue its run with --resume, replace its "
                "jaxface outputs with --force, or choose another folder"
            )
        removed = clear_for_force(out, guard, planned_names)
        print(
            f"note: --force: removed {len(removed)} jaxface output(s) from {out}", file=sys.stderr
        )
    claim_outputs(out, planned_names)


# the options of a run in one pass that a segmented run (in this process or on Ray) has no use for
NOT_SEGMENTED = ("video", "max_frames", "checkpoint_every", "store")


def prepare_segmented_folder(pipe, inputs, names, out: Path, options, segmenting) -> None:
    """The folder rules and the job record of a segmented run, in this process or on Ray (the same job: either
    can --resume the other's segments)."""
    record = job_record(
        pipe, inputs, names, options.fps, segmenting.segment_frames, segmenting.frames_of_overlap
    )
    _prepare_folder(out, names, record, options.resume, options.force, inputs=inputs)
    (out / SEGMENTS_DIR).mkdir(exist_ok=True)
    write_text_atomically(out / SEGMENTS_DIR / JOB_FILE, json.dumps(record, indent=1))


def split_done(out: Path, plan, fingerprints: dict, resume: bool) -> tuple[list, list]:
    """(segments already done, segments to run): with ``resume``, a segment whose DONE record matches this job is
    kept."""
    done = [s for s in plan if resume and is_done(out, s, fingerprints[(s.camera, s.index)])]
    return done, [s for s in plan if s not in done]


def run_segmented(
    pipe,
    inputs,
    out_dir,
    *,
    options: RunOptions | None = None,
    segmenting: SegmentOptions | None = None,
    **kwargs,
) -> dict:
    """The job in time segments, one after another in this process: plan, run every segment that is not done yet
    (``resume``: segments whose DONE record matches this job are kept), merge. Returns merge_segments' report
    (``status`` interrupted when a segment was interrupted: continue with ``resume``).

    ``options`` (:class:`~jaxface.job.options.RunOptions`: ``names``, ``fps``, ``resume``, ``force``, ``online``,
    ``progress``) and ``segmenting`` (:class:`~jaxface.scale.segments.SegmentOptions`: ``segment_frames``,
    ``overlap``, ``cameras_per_task``, ``iou_threshold``, ``min_frames``), or their fields as keyword arguments.
    Segments of different cameras with the same frame range run together as one task (one run_job, the cameras
    batched: :mod:`jaxface.scale.tasks`); ``cameras_per_task`` caps a task (1: one camera per run_job)."""
    options = options_from(RunOptions, options, kwargs, "run_segmented")
    segmenting = options_from(SegmentOptions, segmenting, kwargs, "run_segmented")
    no_other_keywords(kwargs, "run_segmented")
    options.refuse("segments", *NOT_SEGMENTED)
    names, fps, resume, progress = options.names, options.fps, options.resume, options.progress
    segment_frames, overlap = segmenting.segment_frames, segmenting.frames_of_overlap
    cameras_per_task = segmenting.cameras_per_task
    inputs = list(inputs)
    check_job_arguments(inputs, names, fps, None)
    names = list(names) if names is not None else camera_names([str(i) for i in inputs])
    open_errors: list = []
    plan = plan_segments(
        inputs,
        names,
        segment_frames,
        overlap,
        fps,
        align=job_alignment(pipe.config),
        errors=open_errors,
    )
    for _name, message in open_errors:
        print(f"error: {message}", file=sys.stderr)
    out = Path(out_dir)
    prepare_segmented_folder(pipe, inputs, names, out, options, segmenting)
    t0 = time.perf_counter()
    ran = 0
    if cameras_per_task is not None:
        plan_tasks([], 1, cameras_per_task)  # a bad value is refused before any work
    seg_fps = segment_fingerprints(pipe, plan, fps)
    done, todo = split_done(out, plan, seg_fps, resume)
    kept = len(done)
    tasks = plan_tasks(todo, 1, cameras_per_task, plan=plan)
    for task in tasks:
        if progress is not False and sys.stderr.isatty():
            print(
                f"{task.describe()}"
                if len(task.segments) > 1
                else f"segment {task.segments[0].camera} {task.segments[0].index}: "
                f"frames {task.segments[0].start + 1}-{task.segments[0].stop}",
                file=sys.stderr,
            )
        _, reports = next(run_tasks_in_process(pipe, [task], out, fps, seg_fps, progress))
        ran += len(task.segments)
        if any(r.get("status") == "interrupted" for r in reports):
            seg = task.segments[0]
            run = {
                "segments_planned": len(plan),
                "interrupted_segment": asdict(seg),
                "interrupted_task": [asdict(s) for s in task.segments],
            }
            write_interrupted_summary(out, run)
            return interrupted_report()
    elapsed = time.perf_counter() - t0
    report = merge_segments(
        pipeline_metadata(pipe),
        plan,
        out,
        final_names=not options.online,
        errors=open_errors,
        gallery=pipe.gallery,
        iou_threshold=segmenting.iou_threshold,
        min_frames=segmenting.min_frames,
        extra={
            "segments_run": ran,
            "segments_kept": kept,
            "segment_frames": segment_frames,
            "overlap": overlap,
            "tasks": [[[s.camera, s.index] for s in t.segments] for t in tasks],
        },
    )
    report["steps"] = max((s.stop for s in plan), default=0)
    report["wall_s"] = round(time.perf_counter() - t0, 3)
    report["camera_frames_per_s"] = (
        round(report["camera_frames"] / elapsed, 2) if elapsed > 0 and ran else None
    )
    return report

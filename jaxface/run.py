"""One run of the job into a folder, as ``jaxface track`` and ``FacePipeline.run`` do it: the online pass, then
the batch pass.

The online pass (:func:`jaxface.runner.run_job`) writes the CSVs, ``summary.json``, the checkpoint and the track
store (:class:`jaxface.trackstore.StoreSink`); when it completes with the store whole, the batch pass
(:func:`jaxface.batch.finalize`) gives every track its final name, groups the unnamed ones and writes the report.
Neither pass starts the other: this module composes them (docs/architecture.md).
"""

import sqlite3
from pathlib import Path

from jaxface.batch import BatchError, finalize, restore_online
from jaxface.rundir import JobError, record_outputs
from jaxface.runner import DirectorySink, _check_job_arguments, run_job
from jaxface.trackstore import StoreError, StoreSink, attach_store


def run_with_store(pipe, inputs, sink: DirectorySink, *, online: bool = False, **job) -> dict:
    """Run the job into ``sink``'s folder with a track store beside it, then the batch pass when it completed
    (``online``: the online names stay). ``job``: the keyword arguments of :func:`jaxface.runner.run_job`.
    Returns run_job's report, with ``batch`` (the batch pass's own report) when it ran."""
    store: StoreSink = attach_store(pipe, sink, online=online, swap_back=restore_online)
    report = run_job(pipe, inputs, store, **job)
    if store.batch_ready:
        try:
            report["batch"] = finalize(  # records the final files in the manifest
                Path(sink.out_dir),
                gallery=pipe.gallery,
                threshold=pipe.threshold,
                online=online,
                keep_online=True,
            )
            return report
        except (BatchError, StoreError, OSError, sqlite3.Error) as exc:
            store.batch_failed(
                report, f"the batch pass (final names, groups) failed: {exc}", report["status"]
            )
    record_outputs(sink.out_dir)  # the files as the job left them: what a later --force may delete
    return report


def run_to_directory(
    pipe,
    inputs: list,
    out_dir,
    *,
    video: bool = False,
    resume: bool = False,
    progress: bool | None = None,
    fps: float | None = None,
    checkpoint_every: int = 100,
    max_frames: int | None = None,
    force: bool = False,
    names: list[str] | None = None,
    store: bool = True,
    online: bool = False,
) -> dict:
    """Run the job into ``out_dir`` (layout: docs/outputs.md). A non-empty ``out_dir`` is refused unless ``resume``
    (continue its checkpoint, after checking it is this job's) or ``force`` (delete this job's earlier outputs there
    first; other files stay). ``store`` also writes ``tracks.db`` and, when the job completes, gives every track its
    final name (docs/batch.md); ``online`` keeps the online names."""
    if resume and force:
        raise JobError(
            "resume and force exclude each other: resume continues a run, force starts it again"
        )
    _check_job_arguments(inputs, names, fps, max_frames)
    sink = DirectorySink(out_dir, video=video, checkpoint_every=checkpoint_every, force=force)
    job = dict(names=names, fps=fps, progress=progress, resume=resume, max_frames=max_frames)
    if not store:
        report = run_job(pipe, inputs, sink, **job)
        record_outputs(sink.out_dir)  # what a later --force may delete
        return report
    return run_with_store(pipe, inputs, sink, online=online, **job)

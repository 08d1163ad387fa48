"""One run of the job into a folder, as ``jaxface track`` and ``FacePipeline.run`` do it: the online pass, then
the batch pass.

The online pass (:func:`jaxface.job.loop.run_job`) writes the CSVs, ``summary.json``, the checkpoint and the track
store (:class:`jaxface.job.store_sink.StoreSink`); when it completes with the store whole, the batch pass
(:func:`jaxface.batch.finalize`) gives every track its final name, groups the unnamed ones and writes the report.
Neither pass starts the other: this module composes them (docs/architecture.md).
"""

import sqlite3
from pathlib import Path

from jaxface.batch import BatchError, finalize, restore_online
from jaxface.job.loop import check_job_arguments, run_job
from jaxface.job.options import RunOptions, no_other_keywords, options_from
from jaxface.job.sinks import DirectorySink
from jaxface.job.store_sink import StoreSink, attach_store
from jaxface.rundir import record_outputs
from jaxface.trackstore import StoreError


def _job_arguments(options: RunOptions) -> dict:
    """The keyword arguments of :func:`jaxface.job.loop.run_job` that ``options`` sets."""
    return dict(
        names=options.names,
        fps=options.fps,
        progress=options.progress,
        resume=options.resume,
        max_frames=options.max_frames,
    )


def run_with_store(
    pipe, inputs, sink: DirectorySink, options: RunOptions | None = None, **kwargs
) -> dict:
    """Run the job into ``sink``'s folder with a track store beside it, then the batch pass when it completed
    (``online``: the online names stay). ``options`` or its fields as keywords (those of run_job's: ``names``,
    ``fps``, ``progress``, ``resume``, ``max_frames``; the sink has the folder's own). Returns run_job's report, with
    ``batch`` (the batch pass's own report) when it ran."""
    options = options_from(RunOptions, options, kwargs, "run_with_store")
    no_other_keywords(kwargs, "run_with_store")
    store: StoreSink = attach_store(pipe, sink, online=options.online, swap_back=restore_online)
    report = run_job(pipe, inputs, store, **_job_arguments(options))
    if store.batch_ready:
        try:
            report["batch"] = finalize(  # records the final files in the manifest
                Path(sink.out_dir),
                gallery=pipe.gallery,
                threshold=pipe.threshold,
                online=options.online,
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
    pipe, inputs: list, out_dir, options: RunOptions | None = None, **kwargs
) -> dict:
    """Run the job into ``out_dir`` (layout: docs/outputs.md). ``options`` (:class:`RunOptions`) or its fields as
    keyword arguments (``video``, ``resume``, ``progress``, ``fps``, ``checkpoint_every``, ``max_frames``, ``force``,
    ``names``, ``store``, ``online``). A non-empty ``out_dir`` is refused unless ``resume`` (continue its
    checkpoint, after checking it is this job's) or ``force`` (delete this job's earlier outputs there first; other
    files stay). ``store`` also writes ``tracks.db`` and, when the job completes, gives every track its final name
    (docs/batch.md); ``online`` keeps the online names."""
    options = options_from(RunOptions, options, kwargs, "run_to_directory")
    no_other_keywords(kwargs, "run_to_directory")
    check_job_arguments(inputs, options.names, options.fps, options.max_frames)
    sink = DirectorySink(
        out_dir,
        video=options.video,
        checkpoint_every=options.checkpoint_every,
        force=options.force,
    )
    if not options.store:
        report = run_job(pipe, inputs, sink, **_job_arguments(options))
        record_outputs(sink.out_dir)  # what a later --force may delete
        return report
    return run_with_store(pipe, inputs, sink, options)

"""The online pass: one step of every camera at a time, from frames to tracks with identities.

* :mod:`~jaxface.job.config`: :class:`PipelineConfig` and its bounds;
* :mod:`~jaxface.job.steps`: the pure, jitted step functions (detect + track, predict, embed);
* :mod:`~jaxface.job.identities`: the identity evidence per track;
* :mod:`~jaxface.job.engine`: :class:`Engine`, the loaded networks and every call of the compiled programs;
* :mod:`~jaxface.job.cameras`: each camera's size and scale, the canvas groups, the tracker state per group;
* :mod:`~jaxface.job.sinks`: the :class:`Sink` protocol, the in-memory and the run-folder sink;
* :mod:`~jaxface.job.store_sink`: the track store's sink (what the batch pass reads);
* :mod:`~jaxface.job.checkpoint`: the checkpoint format and the job's fingerprint (``--resume``);
* :mod:`~jaxface.job.progress`: the progress line;
* :mod:`~jaxface.job.loop`: :func:`run_job`, the loop (read, step, recognise, identities, write).

The job never starts the batch pass: :mod:`jaxface.run` composes the two (docs/architecture.md).
"""

"""Scale-out: one job cut into time segments and tasks, run one after another in this process or on Ray workers,
and merged into one run folder as a plain run writes it (docs/scale.md).

* :mod:`jaxface.scale.segments`: planning the segments, one segment's run, the merge;
* :mod:`jaxface.scale.tasks`: several cameras' segments of one frame range batched in one run;
* :mod:`jaxface.scale.local`: the in-process driver (``jaxface track --segment-frames``);
* :mod:`jaxface.scale.ray_engine`: the Ray driver and workers (``--ray`` / ``--workers``; Ray imported only there).
"""

"""The public face of the job: :class:`FacePipeline` loads the networks once and runs whole jobs.

``FacePipeline`` is the online pass's :class:`~jaxface.job.engine.Engine` (whose :meth:`process` runs the job on
in-memory footage and gives the rows back) plus :meth:`run`: files in, a run folder out, the batch pass after the
online pass (:func:`jaxface.run.run_to_directory`). Identity on tracks, as the framework does it: a track is recognised when it
is born, all live tracks are recognised again every ``recognize_every`` frames, and in between the identity is read
from the track. The pure, jitted steps are re-exported here: :func:`detect_track_step`, :func:`predict_track_step`.
"""

from pathlib import Path

from jaxface.job.config import PipelineConfig
from jaxface.job.engine import Engine
from jaxface.job.options import RunOptions
from jaxface.job.steps import detect_track_step, predict_track_step
from jaxface.run import run_to_directory
from jaxface.rundir import TrackRow

__all__ = ["FacePipeline", "PipelineConfig", "TrackRow", "detect_track_step", "predict_track_step"]


class FacePipeline(Engine):
    """Detector, recogniser, gallery and tracker, loaded once and compiled once for a camera layout.

    >>> pipe = FacePipeline(gallery="people.db")                      # doctest: +SKIP
    >>> rows = pipe.process([frames_cam0, frames_cam1])                # doctest: +SKIP
    >>> pipe.run(["cam0.mp4", "cam1/"], "out/")                        # doctest: +SKIP
    """

    def run(self, inputs: list, out_dir: str | Path, options: RunOptions | None = None, **kwargs):
        """Run the job on files and write the outputs: ``options`` (:class:`~jaxface.job.options.RunOptions`) or its
        fields as keyword arguments (see :func:`jaxface.run.run_to_directory`)."""
        return run_to_directory(self, inputs, out_dir, options, **kwargs)

"""A run's options as one value (jaxface.job.options) and the progress bar (jaxface.job.progress)."""

import pytest

from jaxface.job.options import RunOptions, no_other_keywords, options_from
from jaxface.job.progress import Progress
from jaxface.rundir import JobError


def test_options_from_fields_or_a_value_and_unknown_names_refused():
    kwargs = {"resume": True, "fps": 12.5, "workers": 2}
    options = options_from(RunOptions, None, kwargs, "f")
    assert (options.resume, options.fps) == (True, 12.5) and kwargs == {"workers": 2}
    given = RunOptions(online=True)
    assert options_from(RunOptions, given, {}, "f") is given
    assert options_from(RunOptions, given, {"fps": 5.0}, "f") == RunOptions(online=True, fps=5.0)
    with pytest.raises(TypeError, match="f: expected a RunOptions, got dict"):
        options_from(RunOptions, {"fps": 5.0}, {}, "f")
    with pytest.raises(TypeError, match=r"f\(\) got unexpected keyword argument\(s\): workers"):
        no_other_keywords(kwargs, "f")
    no_other_keywords({}, "f")


def test_resume_and_force_exclude_each_other_and_a_driver_refuses_what_it_cannot_do():
    with pytest.raises(JobError, match="resume and force exclude each other"):
        RunOptions(resume=True, force=True)
    with pytest.raises(JobError, match="resume and force exclude each other"):
        options_from(RunOptions, RunOptions(resume=True), {"force": True}, "f")
    RunOptions(fps=10.0).refuse("segments", "video", "max_frames")  # defaults: nothing to refuse
    with pytest.raises(JobError, match="video, max_frames cannot be used with segments"):
        RunOptions(video=True, max_frames=3).refuse("segments", "video", "max_frames")


def test_progress_bar_on_stderr_when_enabled_and_silent_when_not(capsys):
    bar = Progress(10, True, unit="step", start=2)  # a resumed run starts where it was
    bar.skip(2)  # work it already has
    bar.update(5, "3.0 camera-frames/s")
    bar.advance(3, "done")
    bar.close()
    err = capsys.readouterr().err
    assert "8/8" in err and "step" in err and "done" in err
    quiet = Progress(10, False)
    quiet.update(3, "x")
    quiet.advance(2)
    quiet.skip(1)
    quiet.close()
    assert capsys.readouterr().err == ""

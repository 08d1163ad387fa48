"""What a run does with its inputs and its folder, as one value (:class:`RunOptions`), passed whole from the command
line or the public entry points (``FacePipeline.run``, ``run_segmented``, ``run_with_ray``) to the drivers.

The engine's settings are elsewhere: :class:`jaxface.job.config.PipelineConfig` (the networks and the tracker),
:class:`jaxface.scale.segments.SegmentOptions` (time segments), :class:`jaxface.scale.ray_engine.RayOptions`
(workers)."""

from dataclasses import dataclass, fields, replace

from jaxface.rundir import JobError


@dataclass(frozen=True)
class RunOptions:
    """The options of one run (``jaxface track``'s flags of the same names; docs/cli.md).

    ``names``: camera names (default: from the inputs); ``fps``: frame rate of frame folders; ``resume``: continue the
    folder's run; ``force``: replace the folder's jaxface outputs; ``online``: keep the online names (no batch pass);
    ``progress``: the progress bar (None: when stderr is a terminal); ``video``: annotated ``<camera>.mp4``;
    ``checkpoint_every``: steps between checkpoints; ``max_frames``: stop after this many steps; ``store``: write
    ``tracks.db`` and run the batch pass."""

    names: tuple[str, ...] | list[str] | None = None
    fps: float | None = None
    resume: bool = False
    force: bool = False
    online: bool = False
    progress: bool | None = None
    video: bool = False
    checkpoint_every: int = 100
    max_frames: int | None = None
    store: bool = True

    def __post_init__(self):
        if self.resume and self.force:
            raise JobError(
                "resume and force exclude each other: resume continues a run, force starts it again"
            )

    def refuse(self, what: str, *names: str) -> None:
        """Raise JobError when one of the options ``names`` differs from its default (a driver that has no use for
        it: ``what`` says which)."""
        defaults = RunOptions()
        used = [n for n in names if getattr(self, n) != getattr(defaults, n)]
        if used:
            raise JobError(f"{', '.join(used)} cannot be used with {what}")


def options_from(cls, given, kwargs: dict, where: str):
    """``given`` (an instance of the dataclass ``cls``, or None) updated by the keyword arguments in ``kwargs`` that
    are fields of ``cls``; those are removed from ``kwargs``. A public entry point takes either the dataclass or its
    fields as keyword arguments (or both: the keywords win)."""
    if given is not None and not isinstance(given, cls):
        raise TypeError(f"{where}: expected a {cls.__name__}, got {type(given).__name__}")
    names = {f.name for f in fields(cls)}
    mine = {k: kwargs.pop(k) for k in list(kwargs) if k in names}
    if given is None:
        return cls(**mine)
    return replace(given, **mine) if mine else given


def no_other_keywords(kwargs: dict, where: str) -> None:
    """A TypeError for keyword arguments no options class took, as Python raises for an unknown one."""
    if kwargs:
        raise TypeError(
            f"{where}() got unexpected keyword argument(s): {', '.join(sorted(kwargs))}"
        )

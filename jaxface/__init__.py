"""jaxface: multi-camera face detection, recognition and SORT tracking in JAX/Flax.

Importing the package does no work (nothing is loaded or compiled); the names below are imported on first use::

    from jaxface import FacePipeline, PipelineConfig
    pipe = FacePipeline(gallery="people.db")          # loads weights from $JAXFACE_WEIGHTS or the user cache
    pipe.run(["cam0.mp4", "cam1/"], "out/")           # the job of `jaxface track`
    rows = pipe.process([frames0, frames1])            # on (F, H, W, 3) uint8 BGR arrays

The commands keep compiled programs in a persistent cache (``~/.cache/jaxface/jax``); library code
opts in with ``jaxface.enable_compilation_cache()`` (see ``jaxface.compile_cache``).
"""

__version__ = "0.1.0"

_LAZY = {
    "FacePipeline": "jaxface.pipeline",
    "PipelineConfig": "jaxface.pipeline",
    "TrackRow": "jaxface.pipeline",
    "FaceDetector": "jaxface.detector",
    "DetectorConfig": "jaxface.detector",
    "Detections": "jaxface.detector",
    "Recognizer": "jaxface.recognizer",
    "Gallery": "jaxface.gallery",
    "default_weights_dir": "jaxface.weights",
    "enable_compilation_cache": "jaxface.compile_cache",
    "disable_compilation_cache": "jaxface.compile_cache",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'jaxface' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value

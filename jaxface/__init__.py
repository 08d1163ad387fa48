"""jaxface: multi-camera face detection, recognition and SORT tracking in JAX/Flax.

Importing the package does no work: models are built and compiled when first used.
"""

__version__ = "0.1.0"

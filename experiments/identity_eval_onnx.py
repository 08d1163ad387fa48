"""The identity evaluation (experiments/identity_eval) with the job's networks in onnxruntime.

    python experiments/identity_eval_onnx.py --quick --out /tmp/ie_onnx [any identity_eval option]

Exactly ``python -m experiments.identity_eval`` except that every PipelineConfig it makes has
``backend="onnxruntime"``: the tracking mode's detector and recogniser run in onnxruntime (jaxface.ort_backend),
decoding, NMS, SORT and alignment stay JAX. The per-frame mode calls FaceDetector and Recognizer directly, so it
stays JAX and its rows must come out identical to the plain run's (a check on the comparison itself).
"""

import functools
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import experiments.identity_eval.__main__ as identity_eval  # noqa: E402
from jaxface.job.config import PipelineConfig  # noqa: E402

identity_eval.PipelineConfig = functools.partial(PipelineConfig, backend="onnxruntime")

if __name__ == "__main__":
    sys.exit(identity_eval.main())

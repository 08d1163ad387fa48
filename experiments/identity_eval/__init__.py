"""Identity precision / recall / F-score of jaxface with and without tracking, on the YouTube Faces clips.

Run from the repository root::

    python -m experiments.identity_eval            # full protocol, writes experiments/results/identity_eval/

Modules: :mod:`.data` (clips, labels, enrolment split, gallery), :mod:`.scoring` (the per-face rules and metrics, pure
Python/numpy), :mod:`.protocol` (the two modes: per-frame recognition and the tracking pipeline, plus the recall
breakdown), :mod:`.report` (Markdown, JSON and plots). The protocol is written down in ``docs/identity_eval.md``.
"""

"""The batch pass over a finished run: final names from whole tracks, unenrolled people grouped across cameras, the
rows held back before a track was confirmed, relabelling against a changed gallery, enrolment from a run and the
report page (docs/batch.md).

Everything here reads the run folder only, through the run-folder contract (:mod:`jaxface.rundir` for
``summary.json`` and the CSVs, :mod:`jaxface.trackstore`'s store functions for ``tracks.db``): no frame is decoded
and no network runs, so it takes seconds for hours of footage.

* **Final names** (:func:`decide_name`, :mod:`jaxface.batch.naming`): every stored recognition of a track is
  matched against the gallery; each match above the threshold votes for its person with its similarity; the person
  with the largest vote names the whole track, every row of it. ``weighted=True`` multiplies each vote by the
  face's quality (detection score x size x frontalness, :func:`jaxface.trackstore.face_quality`): measured, it
  removed no false name and cost a little recall at 1/3 scale (docs/batch.md), so it is off by default. Faces
  turned beyond ``VOTE_MAX_YAW`` (60 degrees of five-point yaw) cast no vote: that removed the false names of a
  profile face (docs/batch.md).
* **Groups** (:func:`group_tracks`, :mod:`jaxface.batch.grouping`): the tracks left without a name are clustered
  over all cameras by their quality-weighted mean embedding with SciPy's average-linkage hierarchical clustering
  (cosine distance), cut at ``1 - group_threshold``; two tracks seen in the same frame of the same camera get an
  infinite distance (cannot-link), so they never share a group. Groups are labelled ``unknown-1``, ``unknown-2``,
  ... in order of first appearance; plain ``unknown`` is left for a track with no recognition at all.
* **Early rows** (:mod:`jaxface.batch.early`): the rows SORT held back before a track was confirmed join the final
  CSVs under the track's final name.
* **Writing** (:func:`finalize`, :mod:`jaxface.batch.final`): new CSVs and ``summary.json`` are written into
  ``.jaxface_batch/``, then the ``tracks`` table and the batch id commit in one SQLite transaction (the commit
  point), then the files are moved into place. An interrupted pass is rolled forward (committed) or back (not
  committed) by the next one (:func:`recover`), so the CSVs, the summary and the store always agree.
* **Relabel and enrol from a run** (:func:`relabel`, :func:`enroll_from_run`): the pass again with another
  gallery; a group's best stored faces added to a gallery.
* **The report page** (:mod:`jaxface.batch.report`): ``OUTDIR/report.html`` from ``summary.json`` and
  ``tracks.db``.

The evidence a pass reads is in :mod:`jaxface.batch.evidence`.
"""

from jaxface.batch.early import collect_early_rows, load_tentative, with_early_rows
from jaxface.batch.enroll import FACES_FROM_RUN, enroll_from_run
from jaxface.batch.evidence import (
    EXPOSURE_BRIGHT,
    EXPOSURE_DARK,
    BatchError,
    CsvTracks,
    TrackEvidence,
    load_evidence,
    read_csv_tracks,
    thumbnail_exposure,
)
from jaxface.batch.final import finalize, recover, restore_online
from jaxface.batch.grouping import (
    CANNOT_LINK_DISTANCE,
    EXEMPLAR_PAIRS,
    LINKAGES,
    MIN_GROUP_QUALITY,
    TEMPLATE_MODES,
    default_group_threshold,
    group_tracks,
    track_similarity,
)
from jaxface.batch.naming import (
    NAME_GROUPS,
    VOTE_MAX_YAW,
    Decision,
    decide,
    decide_name,
    name_groups_from_run,
    online_name,
)
from jaxface.batch.relabelling import check_run, relabel, store_identity
from jaxface.gallery import GROUP_PREFIX, UNKNOWN  # the labels the pass writes besides names

__all__ = [
    "CANNOT_LINK_DISTANCE",
    "EXEMPLAR_PAIRS",
    "EXPOSURE_BRIGHT",
    "EXPOSURE_DARK",
    "FACES_FROM_RUN",
    "GROUP_PREFIX",
    "LINKAGES",
    "MIN_GROUP_QUALITY",
    "NAME_GROUPS",
    "TEMPLATE_MODES",
    "UNKNOWN",
    "VOTE_MAX_YAW",
    "BatchError",
    "CsvTracks",
    "Decision",
    "TrackEvidence",
    "check_run",
    "collect_early_rows",
    "decide",
    "decide_name",
    "default_group_threshold",
    "enroll_from_run",
    "finalize",
    "group_tracks",
    "load_evidence",
    "load_tentative",
    "name_groups_from_run",
    "online_name",
    "read_csv_tracks",
    "recover",
    "relabel",
    "restore_online",
    "store_identity",
    "thumbnail_exposure",
    "track_similarity",
    "with_early_rows",
]

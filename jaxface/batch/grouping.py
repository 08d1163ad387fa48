"""Groups of the tracks left without a name (docs/batch.md, "Groups"): how one track is compared with another
(:func:`track_similarity`) and the clustering with cannot-link pairs (:func:`group_tracks`)."""

import numpy as np

from jaxface.gallery import default_threshold

# average linkage can never bring a cluster pair holding such a pair under the cut
CANNOT_LINK_DISTANCE = 1e9
# A track is grouped only when one of its faces reaches this quality (else it has no usable face and stays
# 'unknown'): a perfectly frontal, surely detected face of 22 px reaches 0.19, and faces of 11-22 px were found to be
# rarely recognisable (docs/identity_eval.md, the 1/3-scale experiment). Set from that, not tuned (docs/batch.md).
MIN_GROUP_QUALITY = 0.2


def default_group_threshold(variant: str) -> float:
    """The grouping cut, as a cosine similarity: the recogniser's gallery threshold (calibrated on the photos of
    ../shared/data/identities by experiments/eval_recognition.py), i.e. two tracks' mean faces must be as similar
    as a photo must be to an enrolled one to be named."""

    return float(default_threshold(variant))


# ---- groups --------------------------------------------------------------------------------------------------------
# How a track is compared with another (docs/batch.md, "Groups"; measured by experiments/eval_grouping.py):
# 'mean': cosine of the quality-weighted mean templates (default); 'medoid': cosine of each track's medoid
# embedding; 'exemplars': the mean of the EXEMPLAR_PAIRS largest cosines between the two tracks' stored embeddings.
TEMPLATE_MODES = ("mean", "medoid", "exemplars")
EXEMPLAR_PAIRS = 3
# complete linkage keeps cannot-link exactly as average does (a cluster pair's distance is at least the pair's);
# single linkage would not (one close pair merges two clusters whatever else they hold), so it is not offered
LINKAGES = ("average", "complete")


def track_similarity(
    tracks: list, template: str = "mean", weighted: bool = True, pairs: int = EXEMPLAR_PAIRS
) -> np.ndarray:
    """(N, N) cosine similarity between tracks (TrackEvidence) by ``template`` (one of TEMPLATE_MODES)."""
    if template not in TEMPLATE_MODES:
        raise ValueError(f"template must be one of {', '.join(TEMPLATE_MODES)}, got {template!r}")
    if template in ("mean", "medoid"):
        t = np.stack([e.template(weighted) if template == "mean" else e.medoid() for e in tracks])
        return t @ t.T if len(tracks) else np.zeros((0, 0))
    emb = [e.unit_embeddings() for e in tracks]
    n = len(emb)
    sim = np.ones((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            s = (emb[i] @ emb[j].T).ravel()
            k = min(pairs, s.size)
            sim[i, j] = sim[j, i] = float(np.partition(s, s.size - k)[s.size - k :].mean())
    return sim


def group_tracks(
    templates: np.ndarray | None,
    cannot_link,
    threshold: float,
    method: str = "average",
    similarity: np.ndarray | None = None,
) -> np.ndarray:
    """Cluster unit templates (N, D) (or a precomputed (N, N) cosine ``similarity``) by hierarchical clustering
    on cosine distance (SciPy; ``method`` average or complete linkage), cut at distance ``1 - threshold``; pairs
    (i, j) in ``cannot_link`` never end in one cluster. Returns (N,) cluster indices 0..K-1 (arbitrary order)."""
    from scipy.cluster.hierarchy import fcluster, linkage
    from scipy.spatial.distance import squareform

    if method not in LINKAGES:
        raise ValueError(f"linkage must be one of {', '.join(LINKAGES)}, got {method!r}")
    if similarity is None:
        t = np.asarray(templates, np.float64)
        similarity = t @ t.T if len(t) else np.zeros((0, 0))
    n = len(similarity)
    if n == 0:
        return np.zeros((0,), np.int64)
    if n == 1:
        return np.zeros((1,), np.int64)
    dist = np.clip(1.0 - np.asarray(similarity, np.float64), 0.0, 2.0)
    for i, j in cannot_link:
        dist[i, j] = dist[j, i] = CANNOT_LINK_DISTANCE
    np.fill_diagonal(dist, 0.0)
    z = linkage(squareform(dist, checks=False), method=method)
    labels = fcluster(z, t=1.0 - threshold, criterion="distance")
    return labels.astype(np.int64) - 1

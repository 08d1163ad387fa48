"""Groups of the tracks left without a name (docs/batch.md, "Groups"): how one track is compared with another
(:func:`track_similarity`) and the clustering with cannot-link pairs (:func:`group_tracks`)."""

from dataclasses import dataclass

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
    if method not in LINKAGES:
        raise ValueError(f"linkage must be one of {', '.join(LINKAGES)}, got {method!r}")
    if similarity is None:
        t = np.asarray(templates, np.float64)
        similarity = t @ t.T if len(t) else np.zeros((0, 0))
    return _hierarchical(similarity, cannot_link, threshold, method)[0]


def _hierarchical(similarity, cannot_link, threshold: float, method: str):
    """Hierarchical clustering of an (N, N) cosine ``similarity`` on cosine distance with cannot-link pairs, cut at
    distance ``1 - threshold``: (N,) labels 0..K-1 and SciPy's linkage matrix (None for fewer than two tracks)."""
    from scipy.cluster.hierarchy import fcluster, linkage
    from scipy.spatial.distance import squareform

    n = len(similarity)
    if n < 2:
        return np.zeros((n,), np.int64), None
    dist = np.clip(1.0 - np.asarray(similarity, np.float64), 0.0, 2.0)
    for i, j in cannot_link:
        dist[i, j] = dist[j, i] = CANNOT_LINK_DISTANCE
    np.fill_diagonal(dist, 0.0)
    z = linkage(squareform(dist, checks=False), method=method)
    labels = fcluster(z, t=1.0 - threshold, criterion="distance")
    return labels.astype(np.int64) - 1, z


# ---- grouping across recordings (docs/batch.md, "Groups") ----------------------------------------------------------
# One average-linkage pass over the tracks with enough evidence; the tracks with too little evidence (a few frames of
# a poor face) then join a group only on strong evidence, else they are grouped among themselves at that strong cut.
# A track's evidence is the summed quality of its faces of at least MIN_GROUP_QUALITY (a sharp frontal photo: 1 per
# face); below WEAK_EVIDENCE it is held out of the first pass. A held-out track joins the group whose tracks it is
# closest to (average linkage) only when that similarity reaches the cut + STRONG_MARGIN and no other group reaches
# the cut. Chosen on half of the people of experiments/eval_grouping.py --multi and reported on the other half
# (docs/batch.md, "Measured"); GroupingRule(weak_evidence=0) is the grouping before (every usable track in one pass).
WEAK_EVIDENCE = 0.5
STRONG_MARGIN = 0.2
# An optional second pass (measured, off by default: it merged people, docs/batch.md): two groups are linked when
# the mean of the LINK_PAIRS largest cosines between their best faces (each track's LINK_FACES best by quality)
# reaches the cut + link_margin and their tracks' mean faces are, on average, at least link_floor similar.
LINK_FACES = 3
LINK_PAIRS = 3


@dataclass(frozen=True)
class GroupingRule:
    """How the tracks left without a name are grouped (see the constants above)."""

    weak_evidence: float = (
        WEAK_EVIDENCE  # 0: every usable track in the first pass (the grouping before)
    )
    strong_margin: float = STRONG_MARGIN
    link_margin: float | None = None  # None: no second pass
    link_floor: float = 0.25
    link_faces: int = LINK_FACES
    link_pairs: int = LINK_PAIRS

    def __post_init__(self):
        if self.link_faces < 1 or self.link_pairs < 1:
            raise ValueError(
                f"link_faces and link_pairs must be >= 1, got {self.link_faces} and {self.link_pairs}"
            )
        if not self.weak_evidence >= 0 or not self.strong_margin >= 0:
            raise ValueError(
                f"weak_evidence and strong_margin must be >= 0, got {self.weak_evidence} and {self.strong_margin}"
            )

    def describe(self) -> str:
        text = (
            "scipy.cluster.hierarchy average linkage, cosine distance, cannot-link by co-occurrence"
        )
        if self.weak_evidence > 0:
            text += f"; tracks of evidence < {self.weak_evidence} join a group at the cut + {self.strong_margin} only"
        if self.link_margin is not None:
            text += (
                f"; groups linked when their {self.link_pairs} best face pairs reach the cut + {self.link_margin}"
                f" (mean faces >= {self.link_floor})"
            )
        return text


def track_evidence(track, floor: float = MIN_GROUP_QUALITY) -> float:
    """The summed quality of a track's faces of quality >= ``floor``."""
    q = np.asarray(track.quality, np.float64)
    return float(q[q >= floor].sum())


def best_faces(track, k: int) -> np.ndarray:
    """A track's ``k`` best unit embeddings by quality (ties: step order), (min(k, faces), D)."""
    emb = track.unit_embeddings()
    order = np.argsort(-np.asarray(track.quality, np.float64), kind="stable")[:k]
    return emb[order]


def best_face_similarity(
    tracks: list, faces: int = LINK_FACES, pairs: int = LINK_PAIRS
) -> np.ndarray:
    """(N, N): per track pair, the mean of the ``pairs`` largest cosines between their ``faces`` best faces."""
    n = len(tracks)
    if n == 0:
        return np.zeros((0, 0))
    best = [best_faces(t, faces) for t in tracks]
    d = best[0].shape[1]
    # padded to `faces` rows per track; padded rows never rank in the top (cosine -inf)
    stack = np.zeros((n, faces, d), np.float32)
    valid = np.zeros((n, faces), bool)
    for i, b in enumerate(best):
        stack[i, : len(b)] = b
        valid[i, : len(b)] = True
    flat = stack.reshape(n * faces, d)
    out = np.empty((n, n))
    block = max(1, 4_000_000 // max(1, n * faces * faces))
    for s in range(0, n, block):
        e = min(n, s + block)
        sims = (flat[s * faces : e * faces] @ flat.T).reshape(e - s, faces, n, faces)
        ok = valid[s:e, :, None, None] & valid[None, None, :, :]
        sims = np.where(ok, sims, -np.inf).transpose(0, 2, 1, 3).reshape(e - s, n, faces * faces)
        k = min(pairs, faces * faces)
        top = -np.sort(-sims, axis=2)[:, :, :k]
        cnt = np.minimum(k, (valid[s:e].sum(1)[:, None] * valid.sum(1)[None, :]))
        top = np.where(np.isfinite(top), top, 0.0).sum(2)
        out[s:e] = top / np.maximum(cnt, 1)
    return out


def _weakest_links(z, n: int, labels: np.ndarray) -> dict:
    """Per cluster (label): the lowest similarity (1 - distance) of the merges that formed it (None: one track)."""
    out: dict = {}
    if z is None:
        return out
    members: dict = {i: [i] for i in range(n)}
    for step, (a, b, dist, _) in enumerate(z):
        a, b = int(a), int(b)
        m = members.pop(a) + members.pop(b)
        members[n + step] = m
        lab = int(labels[m[0]])
        if all(int(labels[x]) == lab for x in m):
            s = 1.0 - float(dist)
            out[lab] = min(out.get(lab, s), s)
    return out


def _average(sim: np.ndarray, cannot: list, threshold: float):
    """Average linkage over ``sim`` (cosine) with cannot-link pairs; returns (labels, weakest link per label)."""
    labels, z = _hierarchical(sim, cannot, threshold, "average")
    return labels, _weakest_links(z, len(sim), labels)


def cluster_tracks(
    tracks: list,
    cannot_link,
    threshold: float,
    rule: GroupingRule | None = None,
    similarity: np.ndarray | None = None,
    weighted_templates: bool = True,
) -> tuple[np.ndarray, dict]:
    """Group ``tracks`` (TrackEvidence, all with a usable face) by ``rule`` at cut ``threshold`` (cosine); pairs
    (i, j) in ``cannot_link`` never share a group. ``similarity``: the (N, N) track similarity to use in place of
    the quality-weighted mean templates'. Returns (N,) labels 0..K-1 (arbitrary order) and, per label, how the group
    holds together: ``{"weakest_link": lowest similarity of the links that hold it (None: one track),
    "closest_other": the highest average-linkage similarity to the tracks of another group that no cannot-link
    keeps apart (None: no such group)}``."""
    rule = GroupingRule() if rule is None else rule
    n = len(tracks)
    if similarity is None:
        t = np.stack([e.template(weighted_templates) for e in tracks]) if n else np.zeros((0, 1))
        similarity = t @ t.T
    sim = np.asarray(similarity, np.float64)
    cannot = {(min(i, j), max(i, j)) for i, j in cannot_link if i != j}
    if n == 0:
        return np.zeros((0,), np.int64), {}
    strong = [i for i in range(n) if track_evidence(tracks[i]) >= rule.weak_evidence]
    if not strong:  # nothing to hold the weak ones to: they group among themselves as before
        strong = list(range(n))
    pos = {i: k for k, i in enumerate(strong)}
    sub = sim[np.ix_(strong, strong)]
    sub_cannot = [(pos[i], pos[j]) for i, j in cannot if i in pos and j in pos]
    lab, weakest = _average(sub, sub_cannot, threshold)
    groups: dict = {}
    for k, i in enumerate(strong):
        groups.setdefault(int(lab[k]), []).append(i)
    links = {g: weakest.get(g) for g in groups}
    if rule.link_margin is not None and len(groups) > 1:
        groups, links = _link_groups(tracks, groups, links, sim, cannot, threshold, rule)
    # the weak tracks join the group whose tracks they are closest to on strong evidence only (each judged against
    # the groups of the stronger tracks, so the order does not matter); the others are grouped among themselves at
    # the same strong cut
    weak = [i for i in range(n) if i not in pos]
    strong_cut = threshold + rule.strong_margin
    if weak:
        keys = list(groups)
        owner = np.full(n, -1)
        for a, g in enumerate(keys):
            owner[groups[g]] = a
        mean = _group_reduce(sim[weak], owner, len(keys), np.add) / np.bincount(
            owner[owner >= 0], minlength=len(keys)
        )
        row = {i: r for r, i in enumerate(weak)}
        for i, j in cannot:
            for a, b in ((i, j), (j, i)):
                if a in row and owner[b] >= 0:
                    mean[row[a], owner[b]] = -np.inf
        left = []
        for r, i in enumerate(weak):
            order = np.argsort(-mean[r])
            best = float(mean[r, order[0]])
            runner = float(mean[r, order[1]]) if len(order) > 1 else -np.inf
            if best >= strong_cut and runner < threshold:
                g = keys[int(order[0])]
                groups[g].append(i)
                links[g] = best if links[g] is None else min(links[g], best)
            else:
                left.append(i)
        if left:
            at = {i: k for k, i in enumerate(left)}
            lab, weakest = _average(
                sim[np.ix_(left, left)],
                [(at[i], at[j]) for i, j in cannot if i in at and j in at],
                strong_cut,
            )
            top = max(groups, default=-1) + 1
            for k, i in enumerate(left):
                g = top + int(lab[k])
                groups.setdefault(g, []).append(i)
                links[g] = weakest.get(int(lab[k]))
    labels = np.empty(n, np.int64)
    weakest = {}
    for new, (g, members) in enumerate(groups.items()):
        labels[members] = new
        weakest[new] = links[g]
    return labels, _explain(labels, weakest, sim, cannot)


def _link_groups(tracks, groups: dict, links: dict, sim, cannot: set, threshold: float, rule):
    """The second pass: greedily merge the two groups whose best faces agree most, while that reaches the cut +
    ``rule.link_margin``, their tracks' mean faces average at least ``rule.link_floor`` and no cannot-link pair
    lies between them."""
    keys = list(groups)
    members = [list(groups[g]) for g in keys]
    link = [links[g] for g in keys]
    every = sorted(i for m in members for i in m)
    pos = {i: k for k, i in enumerate(every)}
    best = best_face_similarity([tracks[i] for i in every], rule.link_faces, rule.link_pairs)
    k = len(members)
    idx = [np.array([pos[i] for i in m]) for m in members]
    # group x group: best-face link (max over member pairs), summed mean-face similarity, cannot-link
    bad = np.zeros((k, k), bool)
    owner = {i: a for a, m in enumerate(members) for i in m}
    for i, j in cannot:
        if i in owner and j in owner:
            bad[owner[i], owner[j]] = bad[owner[j], owner[i]] = True
    g_of = np.empty(len(every), np.int64)
    for a, m in enumerate(idx):
        g_of[m] = a
    gl = _group_reduce(_group_reduce(best, g_of, k, np.maximum).T, g_of, k, np.maximum)
    np.fill_diagonal(gl, -np.inf)
    sub = sim[np.ix_(every, every)]
    gs = _group_reduce(_group_reduce(sub, g_of, k, np.add).T, g_of, k, np.add)
    size = np.array([len(m) for m in members], np.float64)
    alive = np.ones(k, bool)
    cut = threshold + rule.link_margin
    while True:
        mean = gs / np.maximum(size[:, None] * size[None, :], 1)
        ok = alive[:, None] & alive[None, :] & ~bad & (mean >= rule.link_floor) & (gl >= cut)
        np.fill_diagonal(ok, False)
        if not ok.any():
            break
        score = np.where(ok, gl, -np.inf)
        a, b = np.unravel_index(int(np.argmax(score)), score.shape)
        a, b = min(a, b), max(a, b)
        s = float(gl[a, b])
        members[a] += members[b]
        link[a] = min(x for x in (link[a], link[b], s) if x is not None)
        gl[a] = gl[:, a] = np.maximum(gl[a], gl[b])
        gs[a] = gs[:, a] = gs[a] + gs[b]
        bad[a] = bad[:, a] = bad[a] | bad[b]
        size[a] += size[b]
        alive[b] = False
        gl[b] = gl[:, b] = -np.inf
        gl[a, a] = -np.inf
    out_groups, out_links = {}, {}
    for a in range(k):
        if alive[a]:
            out_groups[keys[a]] = members[a]
            out_links[keys[a]] = link[a]
    return out_groups, out_links


def _group_reduce(mat: np.ndarray, owner: np.ndarray, k: int, ufunc) -> np.ndarray:
    """(R, k): ``ufunc`` (np.add or np.maximum) over the columns of ``mat`` (R, C) that belong to each of k groups
    (``owner``: (C,) group of each column, -1: none); a group with no column gets 0 (add) or -inf (maximum)."""
    owner = np.asarray(owner)
    keep = np.flatnonzero(owner >= 0)
    order = keep[np.argsort(owner[keep], kind="stable")]
    out = np.full((mat.shape[0], k), 0.0 if ufunc is np.add else -np.inf)
    if len(order) == 0:
        return out
    g = owner[order]
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
    out[:, g[starts]] = ufunc.reduceat(np.asarray(mat, np.float64)[:, order], starts, axis=1)
    return out


def _explain(labels: np.ndarray, weakest: dict, sim: np.ndarray, cannot: set) -> dict:
    """Per label: its weakest link and the closest other group (average linkage over the tracks' similarity)."""
    out = {}
    labs = sorted({int(x) for x in labels})
    k = max(labs) + 1
    size = np.bincount(labels, minlength=k).astype(np.float64)
    mean = _group_reduce(_group_reduce(sim, labels, k, np.add).T, labels, k, np.add)
    mean /= np.maximum(size[:, None] * size[None, :], 1)
    np.fill_diagonal(mean, -np.inf)
    for i, j in cannot:  # groups seen together are never candidates for one another
        mean[labels[i], labels[j]] = mean[labels[j], labels[i]] = -np.inf
    for lab in labs:
        mine = np.flatnonzero(labels == lab)
        closest = float(mean[lab].max()) if k > 1 else None
        closest = None if closest is None or not np.isfinite(closest) else closest
        w = weakest.get(lab)
        out[lab] = {
            "weakest_link": None if w is None or len(mine) < 2 else float(w),
            "closest_other": closest,
        }
    return out

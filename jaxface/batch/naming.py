"""The final label of every track (docs/batch.md): the name voted by all its recognitions (:func:`decide_name`),
the online rule for comparison (:func:`online_name`), the groups of the unnamed ones and the groups that take the
name of a person named elsewhere in the run (:func:`name_groups_from_run`), all in :func:`decide`."""

from collections import Counter, defaultdict
from dataclasses import dataclass

import numpy as np

from jaxface.batch.evidence import CsvTracks
from jaxface.batch.grouping import GroupingRule, cluster_tracks, group_tracks, track_similarity
from jaxface.gallery import GROUP_PREFIX, UNKNOWN

# Name votes of faces turned further than this (|yaw| degrees, five-point pose: jaxface.pose.VOTE_MAX_YAW_DEG) do
# not count (decide_name); None: every face votes. Measured in docs/batch.md ("Face quality from head pose"): 45 and
# 60 both removed the false names of a profile face (five-point yaw 65-75) at no recall cost on the identity
# evaluation; 45 also silenced a correctly enrolled three-quarter face (Aaron_Guiel's first frames, five-point yaw
# 47-69, tests/job/test_job_faults_and_resume.py), so the gate sits at 60.
VOTE_MAX_YAW = 60.0
# A group close to the tracks of a person the gallery named in the same run takes that name (name_groups_from_run):
# on by default because it was measured to keep precision (experiments/eval_grouping.py: no wrong name added on
# the identity evaluation's footage, on the grouping cases with half of the people enrolled, and the hamilton
# clip's group of Lin-Manuel Miranda's first frames takes his name; docs/batch.md).
NAME_GROUPS = True


# ---- names ---------------------------------------------------------------------------------------------------------
def decide_name(
    names,
    similarity,
    known,
    quality,
    weighted: bool = True,
    min_share: float = 0.0,
    yaw=None,
    max_yaw: float | None = None,
) -> tuple[str | None, float]:
    """The final name of one track from all its recognitions (in step order): every known match votes for its
    person with ``weight x similarity`` (weight = face quality, or 1 with ``weighted=False`` or when every quality
    is 0); the largest vote wins (ties: the person voted first). Returns (name or None, weighted mean similarity
    of the winner's votes). With ``max_yaw`` (degrees) a face whose ``yaw`` is known and beyond it casts no vote
    (an unknown, NaN, yaw votes); a track left with no vote gets None (it is grouped, or stays unknown without a
    usable face). With ``min_share`` > 0 the winner also needs that share of the track's total weight
    (an experiment option, off by default: eval_grouping --names measures it)."""
    q = np.asarray(quality, np.float64)
    w = q if (weighted and q.sum() > 0) else np.ones_like(q)
    if max_yaw is not None and yaw is not None:
        y = np.abs(np.asarray(yaw, np.float64))
        if y.shape != w.shape:
            raise ValueError(f"yaw has {y.shape} values for {w.shape} recognitions")
        w = np.where(y > max_yaw, 0.0, w)  # NaN > max_yaw is False: an unknown pose votes
    votes: dict[str, float] = {}
    weights: dict[str, float] = {}
    for n, s, k, wi in zip(names, similarity, known, w):
        if k and wi > 0:
            votes[n] = votes.get(n, 0.0) + float(wi) * float(s)
            weights[n] = weights.get(n, 0.0) + float(wi)
    if not votes:
        return None, -1.0
    best = max(votes, key=votes.get)
    if weights[best] < min_share * float(
        w.sum()
    ):  # too little of the track's (weighted) faces say so
        return None, -1.0
    return best, votes[best] / weights[best]


def online_name(names, similarity, known) -> tuple[str, float]:
    """The online rule of ``jaxface.job.identities.TrackIdentities`` over the whole track (similarity summed per name)."""
    name, sim = decide_name(names, similarity, known, np.ones(len(names)), weighted=False)
    if name is None:
        return UNKNOWN, float(similarity[-1]) if len(similarity) else -1.0
    return name, sim


def name_groups_from_run(groups: dict, named: dict, similarity, together, threshold: float) -> dict:
    """Which groups take the name of a person named (by the gallery) on other tracks of the same run.

    ``groups``: label -> [track index]; ``named``: name -> [track index]; ``similarity``: (N, N) track cosine
    similarity over those indices; ``together``: set of (i, j) index pairs seen in one frame of one camera.
    A group takes name N when the average-linkage similarity between its tracks and N's tracks (the mean of the
    pairs' cosines, as grouping compares clusters) reaches ``threshold`` (the grouping cut: the group would have
    been merged with N's tracks had they been unnamed), no track of the group was seen in a frame together with
    one of N's tracks (then they are different people), and no other name also reaches the cut (ambiguous: no
    name). Returns label -> (name, that mean similarity)."""
    out = {}
    for label, members in groups.items():
        hits = []
        for name, tracks in named.items():
            if any((a, b) in together or (b, a) in together for a in members for b in tracks):
                continue
            s = float(np.mean([similarity[a][b] for a in members for b in tracks]))
            if s >= threshold:
                hits.append((s, name))
        if len(hits) == 1:
            out[label] = (hits[0][1], hits[0][0])
    return out


# ---- the pass ------------------------------------------------------------------------------------------------------
@dataclass
class Decision:
    identity: str
    similarity: float
    online_identity: str
    online_similarity: float
    named_from_run: bool = (
        False  # a group that took the name of a person named elsewhere in the run
    )


def decide(
    evidence: dict,
    csv_tracks: CsvTracks,
    gallery,
    threshold: float,
    group_threshold: float,
    camera_order: list[str],
    weighted: bool = False,
    min_group_quality: float = 0.0,
    min_share: float = 0.0,
    weighted_templates: bool = True,
    template: str = "mean",
    linkage: str = "average",
    name_groups: bool = False,
    max_yaw: float | None = VOTE_MAX_YAW,
    grouping: GroupingRule | None = None,
    explain: dict | None = None,
) -> dict[tuple[str, int], Decision]:
    """Final label of every reported track (a gallery name, ``unknown-<k>`` or ``unknown``). An unnamed track
    whose best face quality is below ``min_group_quality`` has no usable face: it stays ``unknown``. Groups are
    formed by ``template`` similarity (TEMPLATE_MODES) and ``linkage`` (LINKAGES); with ``name_groups`` a group
    close to the tracks of one person named in this run takes that name (:func:`name_groups_from_run`). With
    ``max_yaw`` (default VOTE_MAX_YAW) faces turned further cast no name vote; a track left without a vote is
    treated as unnamed: grouped when it has a usable face, else ``unknown``. ``grouping``: the GroupingRule of
    mean templates with average linkage (default GroupingRule(): jaxface.batch.grouping.GROUPING); the other
    ``template`` / ``linkage`` choices use :func:`group_tracks` alone. ``explain``: a dict that receives, per
    ``unknown-<k>`` label, how sure its grouping is (:func:`cluster_tracks`: weakest link, closest other group,
    tracks)."""
    keys = sorted(csv_tracks.rows, key=lambda k: (camera_order.index(k[0]), k[1]))
    out: dict[tuple[str, int], Decision] = {}
    unnamed = []
    for key in keys:
        ev = evidence.get(key)
        if ev is None:
            out[key] = Decision(UNKNOWN, -1.0, UNKNOWN, -1.0)
            continue
        if gallery is not None:
            m = gallery.match(np.stack(ev.embeddings), threshold)
            sims, known, names = m.similarity, m.known, m.names
            on_name, on_sim = online_name(names, sims, known)
            yaw = ev.yaw if len(ev.yaw) == len(ev.quality) else None
            name, sim = decide_name(
                names, sims, known, ev.quality, weighted, min_share, yaw, max_yaw
            )
        else:
            on_name, on_sim, name, sim = UNKNOWN, -1.0, None, -1.0
        if name is None:
            best = -1.0
            if gallery is not None:
                best = float(gallery.match(ev.template()[None], threshold).similarity[0])
            usable = max(ev.quality) >= min_group_quality
            out[key] = Decision("" if usable else UNKNOWN, best, on_name, on_sim)
            if usable:
                unnamed.append(key)
        else:
            out[key] = Decision(name, sim, on_name, on_sim)
    if unnamed:
        # the named tracks join the similarity matrix only when groups may take their names
        named = [
            k
            for k in keys
            if name_groups and k in evidence and out[k].identity not in ("", UNKNOWN)
        ]
        every = unnamed + named
        index = {k: i for i, k in enumerate(every)}
        together = {
            (index[a], index[b]) for a, b in csv_tracks.together if a in index and b in index
        }
        sim = track_similarity([evidence[k] for k in every], template, weighted_templates)
        n = len(unnamed)
        links = [(i, j) for i, j in together if i < n and j < n]
        if template == "mean" and linkage == "average":
            labels, how = cluster_tracks(
                [evidence[k] for k in unnamed],
                links,
                group_threshold,
                grouping,
                similarity=sim[:n, :n],
            )
        else:
            labels, how = (
                group_tracks(None, links, group_threshold, linkage, similarity=sim[:n, :n]),
                {},
            )
        taken = {}
        if named:
            groups = defaultdict(list)
            for i, lab in enumerate(labels):
                groups[int(lab)].append(i)
            people = defaultdict(list)
            for k in named:
                people[out[k].identity].append(index[k])
            taken = name_groups_from_run(groups, people, sim, together, group_threshold)
        first_seen = {}
        for k, lab in zip(unnamed, labels):
            if int(lab) in taken:
                d = out[k]
                d.identity, d.similarity = taken[int(lab)]
                d.named_from_run = True
                continue
            order = (csv_tracks.first[k], camera_order.index(k[0]), k[1])
            first_seen[lab] = min(first_seen.get(lab, order), order)
        rank = {lab: r + 1 for r, lab in enumerate(sorted(first_seen, key=first_seen.get))}
        for k, lab in zip(unnamed, labels):
            if lab in rank:
                out[k].identity = f"{GROUP_PREFIX}{rank[lab]}"
        if explain is not None:
            sizes = Counter(int(lab) for lab in labels)
            for lab, r in rank.items():
                info = how.get(int(lab), {"weakest_link": None, "closest_other": None})
                explain[f"{GROUP_PREFIX}{r}"] = {**info, "tracks": sizes[int(lab)]}
    return out

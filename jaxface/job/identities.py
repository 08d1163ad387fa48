"""Identity evidence per track, as the online pass keeps it between steps."""

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from jaxface.job.config import UNKNOWN


@dataclass
class TrackVotes:
    """One track's votes in the online pass (the batch pass has its own, whole-track :class:`jaxface.batch.TrackEvidence`)."""

    votes: dict = field(default_factory=lambda: defaultdict(float))  # name -> summed similarity
    counts: dict = field(default_factory=lambda: defaultdict(int))  # name -> recognitions
    recognitions: int = 0
    last_similarity: float = -1.0
    appearance: np.ndarray | None = None  # summed identity-network embeddings (option)
    linked: tuple[str, float] | None = (
        None  # name inherited from a lost track by appearance (option)
    )


class TrackIdentities:
    """Identity evidence per (camera, track id): the similarity of every confident recognition is summed per name,
    and the track's name is the one with the largest sum, so one bad frame cannot flip it; recognitions below the
    gallery threshold count as seen but add no vote, and a track with no vote is 'unknown'."""

    def __init__(self, link_threshold: float = 0.9, memory_frames: int = 125):
        self.tracks: dict[tuple[int, int], TrackVotes] = {}
        self.link_threshold = link_threshold
        self.memory_frames = memory_frames
        self.lost: dict[int, list] = defaultdict(
            list
        )  # camera -> [(name, unit appearance, step lost)]
        self.step = 0
        # tracks whose recognition is queued (the default mode's batched embeddings): seen, evidence to come
        self._expected: set[tuple[int, int]] = set()

    def expect(self, camera: int, track_id: int) -> None:
        """A recognition of the track is on its way (embedded later in a batch): :meth:`has` is True from now,
        as it would be after :meth:`add`, so the next steps choose the same faces as the per-step path."""
        self._expected.add((camera, track_id))

    def add_appearance(self, camera: int, track_id: int, embedding: np.ndarray) -> None:
        """Accumulate an identity-network embedding; an unnamed track is linked to the most similar recently lost
        named track of its camera when the cosine similarity reaches ``link_threshold``."""
        ev = self.tracks.setdefault((camera, track_id), TrackVotes())
        ev.appearance = (
            embedding.astype(np.float64) if ev.appearance is None else ev.appearance + embedding
        )
        if ev.votes or not self.lost.get(camera):
            return
        unit = ev.appearance / max(np.linalg.norm(ev.appearance), 1e-12)
        best = max(
            ((float(unit @ emb), name) for name, emb, _ in self.lost[camera]), default=(-1.0, "")
        )
        ev.linked = (best[1], best[0]) if best[0] >= self.link_threshold else None

    def add(self, camera: int, track_id: int, name: str, similarity: float, known: bool) -> None:
        self._expected.discard((camera, track_id))
        ev = self.tracks.setdefault((camera, track_id), TrackVotes())
        ev.recognitions += 1
        ev.last_similarity = float(similarity)
        if known:
            ev.votes[name] += float(similarity)
            ev.counts[name] += 1

    def identity(self, camera: int, track_id: int) -> tuple[str, float]:
        """(name, mean similarity of its votes) or ('unknown', last similarity)."""
        ev = self.tracks.get((camera, track_id))
        if ev is None:
            return UNKNOWN, -1.0
        if not ev.votes:
            if ev.linked is not None:
                return ev.linked
            return UNKNOWN, ev.last_similarity
        name = max(ev.votes, key=ev.votes.get)
        return name, ev.votes[name] / ev.counts[name]

    def has(self, camera: int, track_id: int) -> bool:
        return (camera, track_id) in self.tracks or (camera, track_id) in self._expected

    def is_known(self, camera: int, track_id: int) -> bool:
        ev = self.tracks.get((camera, track_id))
        return bool(ev and ev.votes)

    def forget_dead(self, camera: int, alive_ids: set[int]) -> None:
        """Drop the evidence of tracks that no longer exist (keeps memory flat over long footage)."""
        for key in [k for k in self.tracks if k[0] == camera and k[1] not in alive_ids]:
            ev = self.tracks.pop(key)
            if ev.appearance is not None and ev.votes and self.memory_frames > 0:
                name = max(ev.votes, key=ev.votes.get)
                unit = ev.appearance / max(np.linalg.norm(ev.appearance), 1e-12)
                self.lost[camera].append((name, unit, self.step))
        if camera in self.lost:
            self.lost[camera] = [
                x for x in self.lost[camera] if self.step - x[2] <= self.memory_frames
            ]

    def to_json(self) -> dict:
        tracks = {
            f"{c}:{t}": {
                "votes": dict(e.votes),
                "counts": dict(e.counts),
                "recognitions": e.recognitions,
                "last_similarity": e.last_similarity,
                "linked": e.linked,
                "appearance": None if e.appearance is None else e.appearance.tolist(),
            }
            for (c, t), e in self.tracks.items()
        }
        lost = {str(c): [[n, emb.tolist(), s] for n, emb, s in v] for c, v in self.lost.items()}
        return {
            "tracks": tracks,
            "lost": lost,
            "step": self.step,
            "link_threshold": self.link_threshold,
            "memory_frames": self.memory_frames,
        }

    @classmethod
    def from_json(cls, data: dict) -> "TrackIdentities":
        out = cls(data["link_threshold"], data["memory_frames"])
        out.step = data["step"]
        for key, e in data["tracks"].items():
            c, t = (int(v) for v in key.split(":"))
            ev = TrackVotes(recognitions=e["recognitions"], last_similarity=e["last_similarity"])
            ev.votes.update(e["votes"])
            ev.counts.update(e["counts"])
            ev.linked = tuple(e["linked"]) if e.get("linked") else None
            ev.appearance = None if e.get("appearance") is None else np.asarray(e["appearance"])
            out.tracks[(c, t)] = ev
        for c, items in data["lost"].items():
            out.lost[int(c)] = [(n, np.asarray(emb), s) for n, emb, s in items]
        return out

"""Gallery store: create, reopen, update, inspect, match, and refusal of other models' galleries."""

import sqlite3

import jax
import numpy as np
import pytest

from jaxface.gallery import (
    UNKNOWN,
    Gallery,
    GalleryError,
    default_threshold,
    match_embeddings,
)

IDENTITY = {
    "recognizer": "mobilefacenet",
    "variant": "foamliu-112x112-128d",
    "embedding_size": 8,
    "weights_sha256": "90a00ba1" + "0" * 56,
}


def unit(v):
    v = np.asarray(v, np.float32)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def basis(i, d=8):
    v = np.zeros(d, np.float32)
    v[i] = 1.0
    return v


@pytest.fixture
def gallery_path(tmp_path):
    return tmp_path / "people.db"


def test_create_reopen_update_inspect(gallery_path):
    with Gallery.create(gallery_path, IDENTITY) as g:
        assert g.add_photo("Alice", basis(0), "a/1.jpg", "h1", box=[1, 2, 30, 40], det_score=0.99)
        assert g.add_photo("Alice", basis(1), "a/2.jpg", "h2")
        assert g.add_photo("Bob", basis(2), "b/1.jpg", "h3")
        assert not g.add_photo(
            "alice", basis(0), "a/1-copy.jpg", "h1"
        )  # same photo, same person (any case)
    with Gallery.open(gallery_path, IDENTITY) as g:
        assert g.people() == [("Alice", 2), ("Bob", 1)]
        assert g.person_name("ALICE") == "Alice"
        photos = g.photos("Alice")
        assert [p["source"] for p in photos] == ["a/1.jpg", "a/2.jpg"]
        assert photos[0]["box"] == [1, 2, 30, 40] and photos[0]["det_score"] == pytest.approx(0.99)
        assert g.find_photo("h3") == [("Bob", "b/1.jpg")]
        emb, owners, names = g.embeddings()
        assert emb.shape == (3, 8) and names == ["Alice", "Bob"] and owners.tolist() == [0, 0, 1]
        g.add_photo("Carol", basis(3), "c/1.jpg", "h4")
        assert g.remove_person("bob") == 1
        assert g.remove_person("nobody") == 0
        info = g.summary()
        assert info["num_people"] == 2 and info["num_photos"] == 3
        assert info["variant"] == IDENTITY["variant"] and info["embedding_size"] == "8"
    # plain sqlite3 can read it (the format is documented)
    with sqlite3.connect(gallery_path) as db:
        rows = dict(
            db.execute(
                "SELECT name, COUNT(*) FROM people JOIN photos ON people.id = person_id GROUP BY name"
            )
        )
        blob = db.execute("SELECT embedding FROM photos ORDER BY id LIMIT 1").fetchone()[0]
    assert rows == {"Alice": 2, "Carol": 1}
    np.testing.assert_array_equal(np.frombuffer(blob, "<f4"), basis(0))


def test_match_best_over_all_photos_and_unknown(gallery_path):
    with Gallery.create(gallery_path, IDENTITY) as g:
        g.add_photo("Alice", basis(0), "a1", "h1")
        g.add_photo("Alice", basis(1), "a2", "h2")
        g.add_photo("Bob", unit([0.6, 0.0, 0.8, 0, 0, 0, 0, 0]), "b1", "h3")
        queries = np.stack(
            [
                unit([0.1, 0.9, 0.2, 0, 0, 0, 0, 0]),  # closest to Alice's second photo
                unit([0.5, 0.0, 0.9, 0, 0, 0, 0, 0]),  # Bob
                basis(5),  # nobody
            ]
        )
        result = g.match(queries, threshold=0.5)
        assert result.names == ["Alice", "Bob", UNKNOWN]
        assert result.known.tolist() == [True, True, False]
        assert result.person_index.tolist()[2] == -1
        np.testing.assert_allclose(result.similarity[0], queries[0] @ basis(1), rtol=1e-6)
        assert result.best_names[2] in ("Alice", "Bob")
        # the threshold decides: a higher one makes the weaker match unknown
        assert g.match(queries, threshold=0.9999).names == [UNKNOWN] * 3
        # unnormalised queries are normalised
        assert g.match(queries * 7.0, threshold=0.5).names == result.names
        # the jittable function agrees
        emb, owners, _ = g.embeddings()
        person, sim, known = jax.jit(match_embeddings)(queries, emb, owners, 0.5)
        np.testing.assert_array_equal(np.asarray(person), result.person_index)
        np.testing.assert_allclose(np.asarray(sim), result.similarity, rtol=1e-5)
        assert g.match(np.zeros((0, 8))).names == []


def test_empty_gallery_matches_nothing(gallery_path):
    with Gallery.create(gallery_path, IDENTITY) as g:
        result = g.match(np.stack([basis(0), basis(1)]))
        assert result.names == [UNKNOWN, UNKNOWN] and not result.known.any()


def test_thresholds(gallery_path):
    assert default_threshold("foamliu-112x112-128d") == default_threshold("foamliu")
    with Gallery.create(gallery_path, IDENTITY, threshold=0.42) as g:
        assert g.threshold == pytest.approx(0.42)
        g.set_threshold(None)
        assert g.threshold == default_threshold("foamliu")
        g.set_threshold(0.3)
    with Gallery.open(gallery_path) as g:
        assert g.threshold == pytest.approx(0.3)


@pytest.mark.parametrize(
    "change, words",
    [
        (
            {"variant": "xiaoccer-112x96-128d"},
            ["foamliu-112x112-128d", "xiaoccer-112x96-128d", "model variant"],
        ),
        (
            {
                "variant": "insightface-112x112-512d",
                "embedding_size": 512,
                "recognizer": "mobilefacenet512",
            },
            ["8-d", "512-d", "embedding size", "mobilefacenet512"],
        ),
        ({"weights_sha256": "e839247c" + "0" * 56}, ["90a00ba1", "e839247c", "weights"]),
    ],
)
def test_refuses_another_model(gallery_path, change, words):
    Gallery.create(gallery_path, IDENTITY).close()
    with pytest.raises(GalleryError) as info:
        Gallery.open(gallery_path, {**IDENTITY, **change})
    for word in words:
        assert word in str(info.value), str(info.value)


def test_bad_input(gallery_path, tmp_path):
    with Gallery.create(gallery_path, IDENTITY) as g:
        with pytest.raises(GalleryError, match="8-d"):
            g.add_photo("Alice", np.ones(16), "x")
        with pytest.raises(GalleryError, match="reserved"):
            g.add_photo("Unknown", basis(0), "x")
        with pytest.raises(GalleryError, match="empty"):
            g.add_photo("  ", basis(0), "x")
        with pytest.raises(GalleryError, match="not finite"):
            g.add_photo("Alice", np.full(8, np.nan), "x")
    with pytest.raises(GalleryError, match="already exists"):
        Gallery.create(gallery_path, IDENTITY)
    with pytest.raises(GalleryError, match="does not exist"):
        Gallery.open(tmp_path / "missing.db")
    not_db = tmp_path / "notes.db"
    not_db.write_text("hello, this is not a database" * 20)
    with pytest.raises(GalleryError, match="not a jaxface gallery"):
        Gallery.open(not_db)
    other = tmp_path / "other.db"
    with sqlite3.connect(other) as db:
        db.execute("CREATE TABLE things (x)")
    with pytest.raises(GalleryError, match="expected tables meta, people, photos"):
        Gallery.open(other)
    with pytest.raises(GalleryError, match="lacks"):
        Gallery.create(tmp_path / "new.db", {"recognizer": "x"})

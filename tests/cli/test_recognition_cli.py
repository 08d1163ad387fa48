"""``jaxface enroll / identify / embed`` end to end on real photos, in-process (``main(argv)``, no subprocess).

All photos are letterboxed to 320x320 so that the detector compiles one canvas shape for the whole module.
"""

import json
import shutil

import cv2
import numpy as np
import pytest
from conftest import require_shared

from jaxface.cli import main

SIZE = 320


def letterbox(src, dst):
    image = cv2.imread(str(src), cv2.IMREAD_COLOR)
    scale = SIZE / max(image.shape[:2])
    image = cv2.resize(
        image,
        (round(image.shape[1] * scale), round(image.shape[0] * scale)),
        interpolation=cv2.INTER_AREA,
    )
    canvas = np.zeros((SIZE, SIZE, 3), np.uint8)
    canvas[: image.shape[0], : image.shape[1]] = image
    dst.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(dst), canvas)
    return dst


def save_retinaface(folder):
    """RetinaFace without the converter's eager forward check (about 30 s on a loaded 2-core machine); the detector's
    own tests cover that path."""
    from jaxface.models.retinaface import RetinaFaceConfig
    from jaxface.weights import save_model
    from weights_convert.retinaface import convert_state_dict
    from weights_convert.torch_reader import extract_state_dict, load_checkpoint

    source = require_shared("weights", "retinaface_mnet025.pth")
    config = RetinaFaceConfig.mobilenet025()
    params = convert_state_dict(extract_state_dict(load_checkpoint(source)), str(source), config)
    save_model(
        folder,
        "retinaface",
        "retinaface",
        params,
        config.to_dict(),
        {"source_checkpoint": source.name},
    )


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """foamliu through the converter's command line (default name 'mobilefacenet', with its forward check),
    xiaoccer as 'xiaoccer' through convert_file (no forward check: one compile less), plus RetinaFace."""
    from weights_convert import mobilefacenet as convert_mfn
    from weights_convert.__main__ import convert_file
    from weights_convert.__main__ import main as convert_main
    from weights_convert.torch_reader import load_checkpoint

    folder = tmp_path_factory.mktemp("weights")
    foamliu = require_shared("weights", "mobilefacenet_foamliu_112x112.pt")
    assert convert_main(["mobilefacenet", str(foamliu), str(folder)]) == 0
    record = json.loads((folder / "mobilefacenet" / "model.json").read_text())
    assert record["config"]["variant"] == "foamliu" and record["source_sha256"].startswith(
        "90a00ba1"
    )
    xiaoccer = require_shared("weights", "mobilefacenet_xiaoccer_112x96.ckpt")
    original = convert_mfn.convert
    convert_mfn.convert = lambda obj, source: original(obj, source, verify_forward=False)
    try:
        convert_file("mobilefacenet", xiaoccer, folder, "xiaoccer", obj=load_checkpoint(xiaoccer))
    finally:
        convert_mfn.convert = original
    save_retinaface(folder)
    return folder


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    ident = require_shared("data", "identities")
    shared = ident.parent
    root = tmp_path_factory.mktemp("photos")
    out = {
        "obama_1": letterbox(ident / "obama" / "fr_obama.jpg", root / "src" / "obama_1.jpg"),
        "obama_2": letterbox(ident / "obama" / "fr_obama2.jpg", root / "src" / "obama_2.jpg"),
        "obama_3": letterbox(ident / "obama" / "fr_obama3.jpg", root / "src" / "obama_3.jpg"),
        "biden": letterbox(ident / "biden" / "fr_biden.jpg", root / "src" / "biden.jpg"),
        "kit": letterbox(ident / "kit_harington" / "fr_john1.jpeg", root / "src" / "kit.jpg"),
        "group": letterbox(
            shared / "photos" / "fr_obama_and_biden.jpg", root / "src" / "group.jpg"
        ),
        "grass": letterbox(
            shared / "photos" / "no_face" / "fa_grass_no_face.jpg", root / "src" / "grass.jpg"
        ),
        "stranger": letterbox(ident / "unknown" / "isf_1423.jpg", root / "src" / "stranger.jpg"),
    }
    return out


def make_people(root, photos):
    """A messy enrolment folder: what must be enrolled and what must be skipped, with the reason."""
    (root / "Obama").mkdir(parents=True)
    shutil.copy(photos["obama_1"], root / "Obama" / "1.jpg")
    shutil.copy(photos["obama_2"], root / "Obama" / "2.jpg")
    (root / "obama ").mkdir()  # the same name, other case and a trailing space
    shutil.copy(photos["obama_3"], root / "obama " / "3.jpg")
    (root / "biden").mkdir()
    shutil.copy(photos["biden"], root / "biden" / "1.jpg")
    shutil.copy(photos["group"], root / "biden" / "group.jpg")  # several faces
    shutil.copy(photos["grass"], root / "biden" / "grass.jpg")  # no face
    (root / "biden" / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    (root / "biden" / "notes.txt").write_text("not a photo")
    (root / "empty").mkdir()
    (root / "kit").mkdir()
    shutil.copy(photos["obama_1"], root / "kit" / "wrong.jpg")  # the same photo as Obama/1.jpg
    shutil.copy(photos["kit"], root / "kit" / "1.jpg")
    (root / "stray.jpg").write_bytes(photos["biden"].read_bytes())
    return root


def run_cli(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_enroll_reports_every_skip_and_enrols_the_rest(tmp_path, weights, photos, capsys):
    people = make_people(tmp_path / "people", photos)
    gallery = tmp_path / "gallery.db"
    code, out, err = run_cli(
        capsys,
        "enroll",
        people,
        "--gallery",
        gallery,
        "--weights",
        weights,
        "--report",
        tmp_path / "report.json",
    )
    # broken.jpg cannot be read: named, everything else still enrolled, exit 1
    assert code == 1, err
    assert "1 file(s) or folder(s) could not be read" in err and "broken.jpg" in err
    assert "enrolled Obama: 2 photo(s) (new)" in out
    assert "enrolled biden: 1 photo(s)" in out and "enrolled kit: 1 photo(s)" in out
    expected_skips = {
        "obama ": "duplicate name",
        "group.jpg": "faces found",
        "grass.jpg": "no face found",
        "broken.jpg": "unreadable",
        "notes.txt": "not an image file",
        "empty": "empty folder",
        "wrong.jpg": "already enrolled as 'Obama'",
        "stray.jpg": "not inside a person's sub-folder",
    }
    report = json.loads((tmp_path / "report.json").read_text())
    reasons = {
        item["path"].rstrip("/").split("/")[-1]: item["reason"] for item in report["skipped"]
    }
    for name, words in expected_skips.items():
        assert name in reasons and words in reasons[name], (name, reasons)
        assert words in err
    assert report["num_enrolled"] == 4 and len(report["skipped"]) == len(expected_skips)

    # inspect
    code, out, _ = run_cli(capsys, "enroll", "--gallery", gallery, "--list")
    assert code == 0
    assert (
        "3 people, 4 photos" in out and "foamliu-112x112-128d" in out and "Obama: 2 photo(s)" in out
    )

    # re-running only adds what is new; already enrolled photos are not errors
    shutil.copy(photos["obama_3"], people / "Obama" / "3.jpg")
    code, out, err = run_cli(capsys, "enroll", people, "--gallery", gallery, "--weights", weights)
    assert code == 1 and "broken.jpg" in err  # still unreadable
    assert "enrolled Obama: 1 photo(s) (added to existing person)" in out
    assert "already enrolled (unchanged)" in out

    # identify: a known face, a stranger, a group photo, and an unreadable file
    code, out, err = run_cli(
        capsys,
        "identify",
        photos["obama_2"],
        photos["stranger"],
        photos["group"],
        people / "biden" / "broken.jpg",
        "--gallery",
        gallery,
        "--weights",
        weights,
        "--json",
        tmp_path / "ids.json",
    )
    assert code == 1 and "broken.jpg" in err  # one unreadable input, the others still reported
    result = json.loads((tmp_path / "ids.json").read_text())
    by_source = {r["source"].split("/")[-1]: r["faces"] for r in result["images"]}
    assert (
        by_source["obama_2.jpg"][0]["name"] == "Obama"
        and by_source["obama_2.jpg"][0]["similarity"] > 0.6
    )
    assert by_source["stranger.jpg"][0]["name"] == "unknown"
    assert {"Obama", "biden"} <= {f["name"] for f in by_source["group.jpg"]}
    assert "-> Obama (similarity" in out and "-> unknown (best similarity" in out

    # a gallery of another variant is refused, naming both
    code, out, err = run_cli(
        capsys,
        "identify",
        photos["obama_2"],
        "--gallery",
        gallery,
        "--weights",
        weights,
        "--recognizer",
        "xiaoccer",
    )
    assert code == 2
    assert (
        "foamliu-112x112-128d" in err and "xiaoccer-112x96-128d" in err and "model variant" in err
    )
    code, _, err = run_cli(
        capsys,
        "enroll",
        people,
        "--gallery",
        gallery,
        "--weights",
        weights,
        "--recognizer",
        "xiaoccer",
    )
    assert code == 2 and "xiaoccer-112x96-128d" in err

    # remove a person
    code, out, _ = run_cli(capsys, "enroll", "--gallery", gallery, "--remove", "KIT", "--list")
    assert code == 0 and "removed KIT: 1 photo(s)" in out and "2 people, 4 photos" in out


def test_enroll_nothing_usable_exits_1(tmp_path, weights, photos, capsys):
    people = tmp_path / "people"
    (people / "nobody").mkdir(parents=True)
    shutil.copy(photos["grass"], people / "nobody" / "grass.jpg")
    (people / "empty").mkdir()
    code, out, err = run_cli(
        capsys, "enroll", people, "--gallery", tmp_path / "g.db", "--weights", weights
    )
    assert code == 1
    assert "nothing was enrolled" in err and "no face found" in err and "empty folder" in err


def test_enroll_usage_errors(tmp_path, weights, capsys):
    code, _, err = run_cli(
        capsys, "enroll", tmp_path / "missing", "--gallery", tmp_path / "g.db", "--weights", weights
    )
    assert code == 2 and "is not a folder" in err
    (tmp_path / "junk.db").write_text("not sqlite at all" * 50)
    (tmp_path / "people").mkdir()
    code, _, err = run_cli(
        capsys,
        "enroll",
        tmp_path / "people",
        "--gallery",
        tmp_path / "junk.db",
        "--weights",
        weights,
    )
    assert code == 2 and "not a jaxface gallery" in err
    code, _, err = run_cli(
        capsys,
        "identify",
        tmp_path / "x.jpg",
        "--gallery",
        tmp_path / "none.db",
        "--weights",
        weights,
    )
    assert code == 2 and "does not exist" in err
    code, _, err = run_cli(
        capsys,
        "enroll",
        tmp_path / "people",
        "--gallery",
        tmp_path / "g.db",
        "--weights",
        tmp_path / "no_weights",
    )
    assert code == 2 and "weights_convert" in err


def test_embed_aligned_crops(tmp_path, weights, capsys):
    data = np.load(require_shared("fixtures", "mobilefacenet_foamliu.npz"))
    paths = []
    for i in range(5):
        path = tmp_path / f"crop_{i}.png"
        cv2.imwrite(str(path), data["crops_bgr"][i])
        paths.append(path)
    out_file = tmp_path / "emb.npy"
    code, out, err = run_cli(
        capsys, "embed", *paths, "--aligned", "--out", out_file, "--weights", weights
    )
    assert code == 0, err
    emb = np.load(out_file)
    assert emb.shape == (5, 128) and emb.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    ref = data["embedding"][:5]
    cos = (emb * ref).sum(1) / np.linalg.norm(ref, axis=1)
    assert cos.min() > 0.9999
    rows = json.loads(out_file.with_suffix(".json").read_text())["rows"]
    assert [r["source"] for r in rows] == [str(p) for p in paths]

    # a crop of the wrong size for this recogniser: nothing written, expected vs received in the message
    wrong = tmp_path / "wide.png"
    cv2.imwrite(str(wrong), np.zeros((112, 96, 3), np.uint8))
    code, _, err = run_cli(
        capsys,
        "embed",
        paths[0],
        wrong,
        "--aligned",
        "--out",
        tmp_path / "bad.npy",
        "--weights",
        weights,
    )
    assert code == 1 and "must be 112x112" in err and "got 96x112" in err
    assert not (tmp_path / "bad.npy").exists()
    # the 112x96 variant takes it
    code, _, err = run_cli(
        capsys,
        "embed",
        wrong,
        "--aligned",
        "--out",
        tmp_path / "x.npy",
        "--weights",
        weights,
        "--recognizer",
        "xiaoccer",
    )
    assert code == 0, err and np.load(tmp_path / "x.npy").shape == (1, 128)


def test_embed_detects_faces_without_aligned(tmp_path, weights, photos, capsys):
    out_file = tmp_path / "faces.npy"
    code, out, err = run_cli(
        capsys, "embed", photos["group"], photos["grass"], "--out", out_file, "--weights", weights
    )
    assert code == 0, err
    emb = np.load(out_file)
    rows = json.loads(out_file.with_suffix(".json").read_text())["rows"]
    assert emb.shape[0] == len(rows) >= 2
    assert all(r["source"].endswith("group.jpg") for r in rows)
    assert "no face found" in err

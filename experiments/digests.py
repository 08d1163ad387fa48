"""Digests of a fixed set of runs on ../shared data, to show that a change of structure changes no output.

    python -m experiments.digests [--python PYTHON] [--out FILE] [--only NAME ...]

Runs (each as the command line does it, in subprocesses, with the converted weights of ~/.cache/jaxface/weights or
$JAXFACE_WEIGHTS): the README's job (hamilton clip + Aaron_Guiel/5, gallery of identities/), a 4-camera job (four
copies of the hamilton clip), ``--detect-every 2``, segments (``--segment-frames 100``), Ray with 2 workers,
``--online``, ``relabel`` of the README's run against a gallery without one of its people, and the JSON of
``detect`` / ``identify`` on photos. For each run: the sha256 of every CSV, of ``summary.json`` and of the report
page with their time fields removed, and of each table of ``tracks.db``. ``--python`` runs another environment's
package (e.g. a venv whose jaxface is a ``git worktree`` of the commit before a change); compare two result files
with ``--compare A B``.
"""

import argparse
import hashlib
import json
import os
import re
import shutil
import sqlite3
import subprocess
import sys
import tempfile
from pathlib import Path

from jaxface._shared import shared_path
from jaxface._sqlite import sqlite_uri

RESULTS = Path(__file__).resolve().parent / "results"


def shared(*parts: str) -> Path:
    path = shared_path(*parts)
    if path is None:
        sys.exit(
            f"{'/'.join(parts)} not found: set JAXFACE_SHARED or place the shared folder at ../shared"
        )
    return Path(path)


# keys whose values are times, rates, or otherwise differ between two identical runs
_VOLATILE = re.compile(
    r"(^|_)(s|started|ended|id|mtime_ns|timings_s|pid|host|tmp)$|_s$|per_s$|^elapsed|^first_step"
    r"|^per_worker$|^rss_mb$|^cores_used$"
)


def _scrub(value):
    if isinstance(value, dict):
        return {k: _scrub(v) for k, v in value.items() if not _VOLATILE.search(str(k))}
    if isinstance(value, list):
        return [_scrub(v) for v in value]
    return value


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _report_digest(path: Path) -> str:
    text = path.read_text(encoding="utf-8")
    # the page prints the run's times in its run table (<th>key</th><td>value</td>) and when it was generated
    text = re.sub(
        r"<th>([^<]+)</th>\s*<td>[^<]*</td>",
        lambda m: "" if _VOLATILE.search(m.group(1).split()[0]) else m.group(0),
        text,
    )
    # the batch pass's own report, printed as JSON in one cell: its id and durations
    text = re.sub(r"&quot;id&quot;: &quot;[0-9a-f]{32}&quot;", "", text)
    text = re.sub(r"&quot;[a-z_]*_s&quot;: [0-9.e+-]+", "", text)
    text = re.sub(r"report generated [0-9: -]+UTC", "report generated", text)
    return _sha(text.encode())


def _store_digests(path: Path) -> dict:
    out = {}
    con = sqlite3.connect(sqlite_uri(path, "ro"), uri=True)
    try:
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        for t in sorted(tables):
            cols = [r[1] for r in con.execute(f'PRAGMA table_info("{t}")')]
            rows = con.execute(f'SELECT * FROM "{t}"').fetchall()
            if t == "meta":
                rows = [
                    (k, json.dumps(_scrub(json.loads(v)), sort_keys=True) if _is_json(v) else v)
                    for k, v in rows
                    if not _VOLATILE.search(str(k))
                ]
            h = hashlib.sha256(repr(cols).encode())
            for r in sorted(rows, key=repr):
                h.update(repr(r).encode())
            out[t] = f"{len(rows)}:{h.hexdigest()}"
    finally:
        con.close()
    return out


def _is_json(v) -> bool:
    try:
        json.loads(v)
        return True
    except (TypeError, ValueError):
        return False


def folder_digests(out: Path) -> dict:
    d: dict = {"csv": {p.name: _sha(p.read_bytes()) for p in sorted(out.glob("*.csv"))}}
    if (out / "summary.json").is_file():
        summary = json.loads((out / "summary.json").read_text())
        d["summary"] = _sha(json.dumps(_scrub(summary), sort_keys=True).encode())
        d["summary_identities"] = _sha(
            json.dumps(summary.get("identities"), sort_keys=True).encode()
        )
        d["summary_groups"] = _sha(json.dumps(summary.get("groups"), sort_keys=True).encode())
    if (out / "report.html").is_file():
        d["report"] = _report_digest(out / "report.html")
    if (out / "tracks.db").is_file():
        d["store"] = _store_digests(out / "tracks.db")
    return d


def _run(cmd: list[str], env: dict, cwd: Path) -> int:
    proc = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    if proc.returncode not in (0, 1):
        print(proc.stderr[-3000:], file=sys.stderr)
    return proc.returncode


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--python",
        default=sys.executable,
        help="the interpreter that runs the commands: another environment's, to digest another checkout (an "
        "editable install's finder takes precedence over PYTHONPATH, so a checkout needs its own environment)",
    )
    ap.add_argument("--out", default=str(RESULTS / "digests.json"))
    ap.add_argument("--only", nargs="*", help="run only these runs")
    ap.add_argument(
        "--keep", action="store_true", help="keep the run folders (in the temporary folder)"
    )
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two result files")
    args = ap.parse_args(argv)
    if args.compare:
        a, b = (json.loads(Path(p).read_text())["runs"] for p in args.compare)
        bad = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        for k in bad:
            print(f"DIFFERENT {k}:\n  {a.get(k)}\n  {b.get(k)}")
        print(f"{len(set(a) | set(b)) - len(bad)} runs identical, {len(bad)} different")
        return 1 if bad else 0
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    data = shared("data")
    clip = data / "videos" / "fr_short_hamilton_clip.mp4"
    aaron = data / "youtube_faces" / "Aaron_Guiel" / "5"
    jf = [args.python, "-m", "jaxface"]
    # one fixed folder: paths recorded in summaries, stores and pages are the same in every invocation
    tmp = Path(tempfile.gettempdir()) / "jaxface_digests"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    runs: dict = {}
    try:
        gallery = tmp / "people.db"
        _run([*jf, "enroll", str(data / "identities"), "--gallery", str(gallery)], env, tmp)
        fewer = tmp / "fewer"
        fewer.mkdir()
        for p in sorted((data / "identities").iterdir()):
            if p.is_dir() and p.name not in ("lin_manuel_miranda", "unknown"):
                os.symlink(p, fewer / p.name)
        gallery2 = tmp / "fewer.db"
        _run([*jf, "enroll", str(fewer), "--gallery", str(gallery2)], env, tmp)
        cams4 = []
        for k in "abcd":
            (tmp / "cams" / k).mkdir(parents=True)
            shutil.copyfile(clip, tmp / "cams" / k / "cam.mp4")
            cams4.append(str(tmp / "cams" / k / "cam.mp4"))
        readme = [str(clip), str(aaron)]
        track = [*jf, "track", "--gallery", str(gallery), "--quiet"]
        plan = {
            "readme": [*track, *readme],
            "four_cameras": [*track, *cams4],
            "detect_every_2": [*track, *readme, "--detect-every", "2"],
            "segments": [*track, *readme, "--segment-frames", "100"],
            "ray_2_workers": [*track, *readme, "--workers", "2"],
            "online": [*track, *readme, "--online"],
        }
        for name, cmd in plan.items():
            if (
                args.only
                and name not in args.only
                and not (name == "readme" and "relabel" in args.only)
            ):
                continue
            out = tmp / name
            rc = _run([*cmd, "--out", str(out)], env, tmp)
            runs[name] = {"rc": rc, **folder_digests(out)}
            print(name, rc, flush=True)
        if not args.only or "relabel" in args.only:
            out = tmp / "relabel"
            shutil.copytree(tmp / "readme", out)
            rc = _run([*jf, "relabel", str(out), "--gallery", str(gallery2), "--quiet"], env, tmp)
            runs["relabel"] = {"rc": rc, **folder_digests(out)}
            print("relabel", rc, flush=True)
        if not args.only or "photos" in args.only:
            photos = data / "photos"
            images = [str(p) for p in sorted(photos.glob("*.jpg"))[:6]]
            _run([*jf, "detect", *images, "--json", str(tmp / "detect.json")], env, tmp)
            _run(
                [
                    *jf,
                    "identify",
                    *images,
                    "--gallery",
                    str(gallery),
                    "--json",
                    str(tmp / "id.json"),
                ],
                env,
                tmp,
            )
            for n in ("detect.json", "id.json"):
                p = tmp / n
                raw = _scrub(json.loads(p.read_text())) if p.is_file() else None
                runs[f"json_{n}"] = _sha(json.dumps(raw, sort_keys=True).encode())
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    result = {"python": args.python, "runs": runs}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

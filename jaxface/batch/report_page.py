"""The report page's HTML (:mod:`jaxface.batch.report`): plain HTML with inline CSS and no JavaScript, every string
from the data escaped by :func:`_esc`, one card per label with its thumbnails and a timeline on one axis for the
whole page."""

from __future__ import annotations

import base64
import datetime as _dt
import html
import math
import re

from jaxface._text import displayable
from jaxface.batch.report_data import (
    MAX_THUMBS_PER_LABEL,
    STORE_NAME,
    SUMMARY_NAME,
    Entry,
    Store,
    camera_seconds,
    fill_thumbnails,
    is_finite,
    is_int,
    merge_ranges,
    page_order,
    parse_cameras,
    parse_entries,
    short_repr,
)

TIMELINE_BINS = 250
MAX_TRACK_IDS = 30
MAX_PROBLEMS_SHOWN = 50

_CONTROL_RE = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\x7f\ud800-\udfff]")


def _esc(value) -> str:
    """Any value as HTML text safe in element content and in quoted attributes, every character that would not be
    seen as itself made visible: lone surrogates (json allows "\\ud800"; they cannot be written as UTF-8) and C0
    controls become U+FFFD as before; tab, newline, carriage return, C1 controls, format characters (U+202E would
    show a path reversed, U+2066 isolates) and line / paragraph separators are shown as escapes (``\\u202e``,
    :func:`jaxface._text.displayable`)."""
    text = value if isinstance(value, str) else str(value)
    text = displayable(_CONTROL_RE.sub("\ufffd", text))
    return html.escape(text, quote=True)


def _clock(seconds: float, hours: bool) -> str:
    s = int(round(seconds))
    if hours:
        return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"
    return f"{s // 60}:{s % 60:02d}"


def _duration(seconds: float) -> str:
    if seconds < 60:
        return f"{seconds:.1f} s"
    s = int(round(seconds))
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s // 60 % 60:02d} min"


def _tick_step(duration: float) -> float:
    """A round axis step giving at most about 10 ticks."""
    for step in (1, 2, 5, 10, 15, 30, 60, 120, 300, 600, 900, 1800, 3600, 7200, 10800, 21600):
        if duration / step <= 10:
            return float(step)
    return 43200.0 * math.ceil(duration / 43200.0 / 10)


# ------------------------------------------------------------------------------------------------
# rendering

_CSS = """
:root { --bar: #1f6fb4; --group: #b4591f; --unk: #777; --line: #ddd; --label: 11em; }
* { box-sizing: border-box; }
body { font-family: "DejaVu Sans", Arial, Helvetica, sans-serif; margin: 0 auto; max-width: 72em;
  padding: 1em 1.5em 3em; color: #222; background: #fafafa; line-height: 1.35; }
h1 { font-size: 1.6em; margin: 0.3em 0; }
h2 { font-size: 1.3em; margin-top: 1.6em; border-bottom: 2px solid #333; padding-bottom: 0.2em; }
h3 { font-size: 1.15em; margin: 0 0 0.3em; overflow-wrap: anywhere; }
table { border-collapse: collapse; margin: 0.4em 0; font-size: 0.92em; }
th, td { border: 1px solid var(--line); padding: 0.2em 0.5em; text-align: left; vertical-align: top;
  overflow-wrap: anywhere; }
th { background: #eee; white-space: nowrap; overflow-wrap: normal; }
td.n { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap;
  overflow-wrap: normal; }
td.w { white-space: nowrap; overflow-wrap: normal; }
details table th { white-space: normal; }
.banner { padding: 0.6em 0.9em; border-radius: 4px; margin: 0.6em 0; }
.warn { background: #fff3cd; border: 1px solid #e0c060; }
.bad { background: #fde2e2; border: 1px solid #d08080; }
.ok { background: #e3f4e3; border: 1px solid #80b080; }
.card { background: #fff; border: 1px solid #ccc; border-radius: 6px; padding: 0.8em 1em;
  margin: 0.9em 0; }
.kind { color: #555; font-size: 0.9em; margin-bottom: 0.4em; }
.stats { margin: 0.2em 0 0.5em; }
.stats b { font-variant-numeric: tabular-nums; }
.thumbs { display: flex; flex-wrap: wrap; gap: 6px; margin: 0.5em 0; }
.thumbs figure { margin: 0; font-size: 0.72em; color: #555; text-align: center; width: 96px; }
.thumbs figcaption { overflow: hidden; text-overflow: ellipsis; white-space: nowrap; }
.thumbs img { width: 96px; height: 96px; object-fit: cover; display: block; border: 1px solid #999;
  background: #eee; }
.none { color: #777; font-style: italic; font-size: 0.9em; }
.tl { margin: 0.6em 0 0.2em; font-size: 0.85em; }
.lane { display: flex; align-items: center; height: 22px; }
.lane .cam { width: var(--label); flex: none; overflow: hidden; text-overflow: ellipsis;
  white-space: nowrap; padding-right: 0.5em; }
.lane .track { position: relative; flex: 1; height: 16px; background: #eef1f5;
  border-left: 1px solid #999; border-right: 1px solid #999; }
.track i { position: absolute; top: 1px; bottom: 1px; min-width: 2px; background: var(--bar); }
.group .track i { background: var(--group); }
.unknown .track i { background: var(--unk); }
.axis { position: relative; margin-left: var(--label); height: 1.6em; border-top: 1px solid #999;
  color: #555; }
.axis span { position: absolute; top: 0; transform: translateX(-50%); white-space: nowrap;
  padding-top: 2px; }
.axis span::before { content: ""; position: absolute; left: 50%; top: -1px; height: 5px;
  border-left: 1px solid #999; }
.axis span.last { transform: translateX(-100%); }
.axis span.last::before { left: 100%; }
.axis span.first { transform: none; }
.axis span.first::before { left: 0; }
nav a { margin-right: 1em; }
.muted { color: #666; font-size: 0.88em; }
"""


def _stat(label: str, value: str) -> str:
    return f"<span>{_esc(label)} <b>{value}</b></span>"


def _timeline(e: Entry, cameras: list[str], axis_s: float) -> str:
    res = axis_s / TIMELINE_BINS
    hours = axis_s >= 3600

    def when(t: float) -> str:
        return f"{t:.1f} s" if axis_s < 600 else _clock(t, hours)

    lanes = []
    for cam in cameras:
        span = e.cameras.get(cam)
        bars = []
        if span is not None:
            for a, b in merge_ranges(span.ranges, res):
                left = 100.0 * min(a, axis_s) / axis_s
                width = 100.0 * (min(b, axis_s) - min(a, axis_s)) / axis_s
                # one short element per bar: a lane holds up to TIMELINE_BINS + 1 of them
                bars.append(
                    f'<i style="left:{left:.2f}%;width:{width:.2f}%" '
                    f'title="{when(a)}-{when(b)}"></i>'
                )
        lanes.append(
            f'<div class="lane"><span class="cam" title="{_esc(cam)}">{_esc(cam)}</span>'
            f'<div class="track" aria-label="{_esc(cam)}">{"".join(bars)}</div></div>'
        )
    return f'<div class="tl">{"".join(lanes)}{_axis(axis_s)}</div>'


def _axis_label(t: float, axis_s: float) -> str:
    """Seconds on an axis under a minute, min:ss under an hour, h:mm:ss beyond."""
    if axis_s < 60:
        return f"{t:.1f}".rstrip("0").rstrip(".") + " s"
    return _clock(t, axis_s >= 3600)


def _axis(axis_s: float) -> str:
    step = _tick_step(axis_s)
    hours = axis_s >= 3600
    ticks = []
    t = 0.0
    while t <= axis_s + 1e-9:
        ticks.append(t)
        t += step
    parts = []
    for i, t in enumerate(ticks):
        cls = ' class="first"' if i == 0 else ""
        if t > 0 and axis_s - t < 0.06 * axis_s:
            # a tick close to the end would collide with the end label
            continue
        label = _axis_label(t, axis_s)
        parts.append(f'<span{cls} style="left:{100.0 * t / axis_s:.3f}%">{label}</span>')
    parts.append(f'<span class="last" style="left:100%">{_axis_label(axis_s, axis_s)}</span>')
    unit = "h:mm:ss" if hours else "min:ss" if axis_s >= 60 else "seconds"
    tip = f"time from the start of each camera ({unit})"
    return f'<div class="axis" title="{tip}">{"".join(parts)}</div>'


def _grouping_stats(e: Entry) -> list[str]:
    """How sure a group is (summary.json's ``grouping``): its weakest link against the cut, and how close the
    nearest other group comes; a link near the cut or a close other group is the one to check before naming it."""
    g = e.grouping
    if e.kind != "group" or not g:
        return []
    out = []
    if g.get("weakest_link") is not None:
        cut = f" (cut {g['cut']:.2f})" if g.get("cut") is not None else ""
        out.append(_stat("weakest link", f"{g['weakest_link']:.2f}{cut}"))
    elif g.get("cut") is not None:
        out.append(_stat("grouping", "one track"))
    if g.get("closest_other") is not None:
        out.append(_stat("closest other group", f"{g['closest_other']:.2f}"))
    return out


def _card(e: Entry, index: int, cameras: list[str], axis_s: float, store: Store | None) -> str:
    title = e.label if e.label else "(empty name)"
    if e.kind == "person":
        kind = "gallery person"
    elif e.kind == "group":
        kind = "group of faces not in the gallery (one unenrolled person, as grouped)"
    else:
        kind = "faces that could not be named or grouped (no usable face)"
    seen_on = [c for c in cameras if c in e.cameras]
    stats = " &middot; ".join(
        [
            _stat("total time", _esc(_duration(e.seconds))),
            _stat("cameras", f"{len(seen_on)}"),
            _stat("frames", f"{e.total_frames}"),
            _stat("tracks", f"{e.num_tracks}"),
            *_grouping_stats(e),
        ]
    )
    rows = []
    for cam in seen_on:
        s = e.cameras[cam]
        ids = ", ".join(str(t) for t in s.track_ids[:MAX_TRACK_IDS])
        if len(s.track_ids) > MAX_TRACK_IDS:
            ids += f" &hellip; and {len(s.track_ids) - MAX_TRACK_IDS} more"
        first = _duration(s.first_time_s) if s.first_time_s is not None else "?"
        last = _duration(s.last_time_s) if s.last_time_s is not None else "?"
        rows.append(
            f"<tr><td>{_esc(cam)}</td><td class=n>{_esc(first)}</td><td class=n>{_esc(last)}</td>"
            f"<td class=n>{_esc(_duration(s.seconds))}</td><td class=n>{s.frames}</td>"
            f"<td>{ids}</td></tr>"
        )
    table = (
        "<table><tr><th>camera</th><th>first seen</th><th>last seen</th><th>time</th>"
        f"<th>frames</th><th>track ids</th></tr>{''.join(rows)}</table>"
        if rows
        else '<p class="none">seen on no camera</p>'
    )
    if e.thumbs:
        figs = []
        for t in e.thumbs:
            uri = "data:image/jpeg;base64," + base64.b64encode(t.jpeg).decode("ascii")
            cap = f"#{t.track_id} {t.camera}"  # the track first: a long camera name is cut
            tip = f"camera {t.camera}, track {t.track_id}" + (
                f", frame {t.frame}" if t.frame is not None else ""
            )
            if t.quality is not None:
                tip += f", quality {t.quality:.2f}"
            figs.append(
                f'<figure><img src="{uri}" alt="{_esc(tip)}" title="{_esc(tip)}" '
                'width="96" height="96">'
                f"<figcaption>{_esc(cap)}</figcaption></figure>"
            )
        more = ""
        if e.thumbs_available > len(e.thumbs):
            why = "page budget reached" if e.thumbs_cut_by_budget else "best first"
            more = (
                f'<p class="muted">{len(e.thumbs)} of {e.thumbs_available} face crops shown '
                f"({why}; "
                f"at most {MAX_THUMBS_PER_LABEL} per card, the best crop of each track first)</p>"
            )
        thumbs = f'<div class="thumbs">{"".join(figs)}</div>{more}'
    elif store is None or not store.has_thumbnails:
        thumbs = '<p class="none">no thumbnails (no track store)</p>'
    elif e.thumbs_cut_by_budget:
        thumbs = '<p class="none">thumbnails left out: the page budget for images is used up</p>'
    else:
        thumbs = '<p class="none">no face crops stored for these tracks</p>'
    return (
        f'<section class="card {e.kind}" id="c{index}"><h3>{_esc(title)}</h3>'
        f'<div class="kind">{_esc(kind)}</div><div class="stats">{stats}</div>{thumbs}'
        f"{_timeline(e, cameras, axis_s)}{table}</section>"
    )


def _camera_table(
    cams: dict[str, dict], entries: list[Entry], errors: list[dict], store: Store | None
) -> str:
    rows = []
    for name, info in cams.items():
        people = sum(1 for e in entries if e.kind == "person" and name in e.cameras)
        groups = sum(1 for e in entries if e.kind == "group" and name in e.cameras)
        if store is not None and store.tracks_per_camera:
            tracks = store.tracks_per_camera.get(name, 0)
        else:
            ids = set()
            for e in entries:
                if name in e.cameras:
                    ids.update(e.cameras[name].track_ids)
            tracks = len(ids)
        errs = [x for x in errors if x.get("camera") == name]
        fatal = any(x.get("fatal") is True for x in errs)
        frames = info.get("frames_expected")
        size = info.get("size")
        size_text = (
            f"{size[0]}x{size[1]}"
            if isinstance(size, list) and len(size) == 2 and all(is_int(v) for v in size)
            else "?"
        )
        fps = info.get("fps")
        secs = camera_seconds(info)
        err_text = f"{len(errs)}" + (" (camera failed)" if fatal else "")
        rows.append(
            "<tr>"
            f"<td>{_esc(name)}</td><td>{_esc(info.get('path', '?'))}</td>"
            f"<td class=w>{_esc(info.get('kind', '?'))}</td><td class=n>{_esc(size_text)}</td>"
            f"<td class=n>{_esc(f'{fps:.2f}' if is_finite(fps) else '?')}</td>"
            f"<td class=n>{_esc(frames if is_int(frames) else '?')}</td>"
            f"<td class=n>{_esc(_duration(secs) if secs is not None else '?')}</td>"
            f"<td class=n>{tracks}</td><td class=n>{people}</td><td class=n>{groups}</td>"
            f'<td class="n{" bad" if errs else ""}">{_esc(err_text)}</td>'
            "</tr>"
        )
    return (
        "<table><tr><th>camera</th><th>input</th><th>kind</th><th>size</th><th>fps</th>"
        "<th>frames</th><th>duration</th><th>tracks</th><th>people</th><th>groups</th>"
        f"<th>errors</th></tr>{''.join(rows)}</table>"
    )


def _run_table(run, store: Store | None) -> str:
    rows = []
    if isinstance(run, dict):
        for k in sorted(run, key=str)[:40]:
            v = run[k]
            if isinstance(v, str | int | float | bool) or v is None:
                rows.append(f"<tr><th>{_esc(k)}</th><td>{_esc(v)}</td></tr>")
    if store is not None:
        for k in sorted(store.meta)[:20]:
            v = store.meta[k]
            v = v if len(v) <= 300 else v[:297] + "..."
            rows.append(f"<tr><th>{_esc(k)} ({STORE_NAME})</th><td>{_esc(v)}</td></tr>")
    if not rows:
        return ""
    return "<details><summary>run metadata</summary><table>" + "".join(rows) + "</table></details>"


def _errors_table(errors: list[dict]) -> str:
    if not errors:
        return ""
    rows = "".join(
        f"<tr><td>{_esc(x.get('camera', '?'))}</td>"
        f"<td>{'yes' if x.get('fatal') is True else 'no'}</td>"
        f"<td>{_esc(x.get('error', x))}</td></tr>"
        for x in errors[:500]
    )
    more = (
        f"<p>&hellip; and {len(errors) - 500} more in {SUMMARY_NAME}</p>"
        if len(errors) > 500
        else ""
    )
    return (
        f'<h2 id="errors">Errors during the run ({len(errors)})</h2>'
        f"<table><tr><th>camera</th><th>fatal</th><th>error</th></tr>{rows}</table>{more}"
    )


def render(
    summary: dict,
    store: Store | None,
    problems: list[str],
    notes: list[str],
    title: str = "jaxface run",
) -> str:
    """The page for a parsed summary and an opened store (or None); problems met are appended."""
    entries = parse_entries(summary, problems)
    cams = parse_cameras(summary, entries, problems)
    if store is not None and store.con is not None and store.has_thumbnails:
        ordered = page_order(entries)
        fill_thumbnails(store, ordered, problems, notes)
    errors_raw = summary.get("errors", [])
    if not isinstance(errors_raw, list):
        problems.append(f"summary.json: errors: expected a list, got {short_repr(errors_raw)}")
        errors_raw = []
    errors = [x if isinstance(x, dict) else {"error": x} for x in errors_raw]
    camera_names = list(cams)
    axis_s = max(
        [s for s in (camera_seconds(i) for i in cams.values()) if s is not None]
        + [b for e in entries for sp in e.cameras.values() for _, b in sp.ranges]
        + [1.0]
    )
    status = summary.get("status", "?")
    status_text = _esc(status)
    if status == "complete" and not errors:
        banner = f'<div class="banner ok">Run status: <b>{status_text}</b>.</div>'
    elif status == "complete":
        banner = (
            f'<div class="banner warn">Run status: <b>{status_text}</b>, with {len(errors)} '
            'error(s): see <a href="#errors">errors</a>.</div>'
        )
    else:
        why = (
            "the run is still going: this page shows what it had written when the page was made"
            if status == "running"
            else "the run did not finish: this page shows what it had written when it stopped"
        )
        banner = f'<div class="banner bad">Run status: <b>{status_text}</b>: {why}.</div>'
    people = [e for e in page_order(entries) if e.kind == "person"]
    groups = [e for e in page_order(entries) if e.kind == "group"]
    unknown = [e for e in entries if e.kind == "unknown"]
    index = {id(e): i for i, e in enumerate(page_order(entries))}

    def cards(items):
        if not items:
            return '<p class="none">none</p>'
        return "".join(_card(e, index[id(e)], camera_names, axis_s, store) for e in items)

    def links(items):
        return " ".join(
            f'<a href="#c{index[id(e)]}">{_esc(e.label or "(empty name)")}</a>' for e in items[:200]
        )

    shown = problems[:MAX_PROBLEMS_SHOWN]
    prob_html = ""
    if problems:
        more = (
            f"<li>&hellip; and {len(problems) - MAX_PROBLEMS_SHOWN} more</li>"
            if len(problems) > MAX_PROBLEMS_SHOWN
            else ""
        )
        prob_html = (
            f'<div class="banner bad"><b>Problems in the run folder\'s data ({len(problems)})</b>'
            f"<ul>{''.join(f'<li>{_esc(p)}</li>' for p in shown)}{more}</ul></div>"
        )
    note_html = "".join(f'<div class="banner warn">{_esc(n)}</div>' for n in notes)
    generated = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    body = [
        f"<h1>{_esc(title)}</h1>",
        f'<p class="muted">report generated {generated} from {SUMMARY_NAME}'
        f"{' and ' + STORE_NAME if store is not None else ''}; "
        f"{len(camera_names)} camera(s), timeline axis {_esc(_duration(axis_s))}</p>",
        banner,
        prob_html,
        note_html,
        "<nav>"
        f'<a href="#people">people ({len(people)})</a><a href="#groups">groups ({len(groups)})</a>'
        f'<a href="#unknown">unknown</a><a href="#cameras">cameras ({len(camera_names)})</a>'
        + ('<a href="#errors">errors</a>' if errors else "")
        + "</nav>",
        _run_table(summary.get("run"), store),
        f'<h2 id="cameras">Cameras ({len(camera_names)})</h2>',
        _camera_table(cams, entries, errors, store),
        _errors_table(errors),
        f'<h2 id="people">People ({len(people)})</h2>',
        f'<p class="muted">{links(people)}</p>' if people else "",
        cards(people),
        f'<h2 id="groups">Groups of unenrolled people ({len(groups)})</h2>',
        f'<p class="muted">{links(groups)}</p>' if groups else "",
        cards(groups),
        '<h2 id="unknown">Unknown</h2>',
        cards(unknown),
    ]
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta http-equiv="Content-Security-Policy" content="default-src \'none\'; '
        "img-src data:; style-src 'unsafe-inline'\">"
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{_esc(title)}</title><style>{_CSS}</style></head>\n<body>\n"
        + "\n".join(p for p in body if p)
        + "\n</body></html>\n"
    )

"""The self-contained HTML page of a report: inline CSS, images as PNG data URIs, clips as
VP8 WebM data URIs; no script, font or stylesheet is fetched, so it opens offline.

Every number on the page is written by ``Page.num(path)``, which reads it from the report
dict (the content of report.json) at a dotted path and tags it
``<span class="num" data-key="PATH" data-scale="S">`` — the text is value × S with the
shown precision — so the page and report.json cannot disagree (tests parse them back).
"""

from __future__ import annotations

import html as _html
from itertools import groupby
from pathlib import Path

from wmgen.fileio import atomic_write_text

SUMMARY_PER_SECTION = 3
SECTION_ORDER = ("replay", "reconstruction", "surprise", "counterfactuals", "collisions", "fidelity", "closed_loop",
                 "provenance")

_CSS = """
body{font:14px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0;color:#1d232a;background:#f4f5f7}
main{max-width:1180px;margin:0 auto;padding:16px 24px 48px}
header{background:#1d2a3a;color:#fff;padding:14px 24px}header h1{margin:0;font-size:20px}
header p{margin:4px 0 0;color:#c9d3de;font-size:12px;word-break:break-all}
section{background:#fff;border-radius:6px;padding:12px 18px;margin:14px 0;box-shadow:0 1px 2px #0002}
h2{font-size:17px;margin:4px 0 8px}h3{font-size:14px;margin:12px 0 4px}
.method{color:#46515c;font-style:italic;margin:4px 0 8px}
.flags{margin:6px 0;padding-left:20px}.flags li{color:#9b1c1c}.flags li.safety{font-weight:600}
.flags li.safety b{background:#9b1c1c;color:#fff;border-radius:3px;padding:0 5px;margin-right:4px;font-size:12px}
caption{caption-side:top;text-align:left;font-size:12px;color:#46515c;padding:2px 0}
.ok{color:#1f6f3a}.na{color:#6b5200;background:#fff7d6;padding:6px 10px;border-radius:4px}
table{border-collapse:collapse;margin:6px 0;font-size:13px}td,th{border:1px solid #d5d9de;padding:3px 8px;text-align:right}
th{background:#eef1f4}td:first-child,th:first-child{text-align:left}
figure{display:inline-block;margin:6px 10px 6px 0;vertical-align:top;max-width:100%}
figcaption{font-size:12px;color:#46515c;max-width:560px}
img,video{display:block;border:1px solid #d5d9de;image-rendering:pixelated;max-width:100%;height:auto}
.headline{display:flex;flex-wrap:wrap;gap:10px;margin:8px 0}
.headline div{background:#eef1f4;border-radius:5px;padding:6px 12px}.headline b{display:block;font-size:18px}
.thr{font-size:12px;color:#46515c}
"""


def lookup(report: dict, path: str):
    """The value at a dotted path (list items by index): 'sections.surprise.per_appearance.0.kl_mean'."""
    cur = report
    for part in path.split("."):
        cur = cur[int(part)] if isinstance(cur, list) else cur[part]
    return cur


def esc(x) -> str:
    return _html.escape(str(x), quote=True)


class Page:
    def __init__(self, report: dict) -> None:
        self.report = report

    def num(self, path: str, digits: int = 2, scale: float = 1.0, unit: str = "") -> str:
        v = lookup(self.report, path)
        if v is None:
            text = "–"
        elif isinstance(v, bool):
            text = "yes" if v else "no"
        elif isinstance(v, int) and scale == 1.0:
            text = str(v)
        else:
            text = f"{float(v) * scale:.{digits}f}"
        return f'<span class="num" data-key="{esc(path)}" data-scale="{scale:g}">{text}</span>{unit}'


def _figures(items: list[dict], kind: str = "img") -> str:
    out = []
    for it in items:
        if kind == "video":
            # shown at its frame size, which media.clip_tile makes at least twice the sensor's (data-native)
            size = (f' width="{it["width"]}" height="{it["height"]}" data-native="{it["native"]}"'
                    if "width" in it else "")
            body = (f'<video controls loop muted playsinline preload="auto"{size}>'
                    f'<source src="{it["uri"]}" type="video/webm"></video>')
        else:
            body = f'<img src="{it["uri"]}" alt="{esc(it["caption"])}">'
        out.append(f"<figure>{body}<figcaption>{esc(it['caption'])}</figcaption></figure>")
    return "".join(out)


def _table(head: list[str], rows: list[list[str]], *, n: str) -> str:
    """A table (cells are HTML) whose caption states its n: ``n`` is HTML after 'n = '."""
    h = "".join(f"<th>{esc(c)}</th>" for c in head)
    b = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><caption>n = {n}</caption><tr>{h}</tr>{b}</table>"


def _safety_item(text: str) -> str:
    """One safety failure as a list item; ``text`` is HTML."""
    return f'<li class="safety"><b>safety failure</b>{text}</li>'


def _thresholds(sec: dict, page: Page) -> str:
    thr = sec.get("thresholds") or {}
    if not thr:
        return ""
    sid = sec["id"]
    parts = [f"{esc(k)} = {page.num(f'sections.{sid}.thresholds.{k}', 3)}" for k in thr]
    return f'<p class="thr">Thresholds: {", ".join(parts)}</p>'


def _body(sec: dict, page: Page) -> str:
    """Section-specific tables (numbers through page.num)."""
    from wmgen.report import html_sections

    fn = getattr(html_sections, sec["id"], None)
    return fn(sec, page) if fn is not None else ""


def _section(sec: dict, media: dict, page: Page) -> str:
    parts = [f'<section id="{esc(sec["id"])}"><h2>{esc(sec["title"])}</h2>',
             f'<p class="method">Method: {esc(sec["method"])}</p>', _thresholds(sec, page)]
    if not sec.get("available", True):
        parts.append(f'<p class="na">Not available: {esc(sec["note"])}</p></section>')
        return "".join(parts)
    flags = sec.get("flags", [])
    safety = sec.get("safety", [])
    if flags or safety:  # the safety failures first
        parts.append('<ul class="flags">' + "".join(_safety_item(esc(f["text"])) for f in safety)
                     + "".join(f"<li>{esc(f)}</li>" for f in flags) + "</ul>")
    else:
        parts.append('<p class="ok">No threshold crossed.</p>')
    parts.append(_body(sec, page))
    parts.append(_figures(media.get("images", [])))
    parts.append(_figures(media.get("videos", []), "video"))
    parts.append(_figures(media.get("plots", [])))
    parts.append("</section>")
    return "".join(parts)


def _summary(report: dict, page: Page) -> str:
    s = report["summary"]
    labels = {"safety_failures": ("closed-loop safety failures", "", 0),
              "psnr_mean_db": ("mean PSNR", " dB", 1), "miou_mean": ("mean BEV mIoU", "", 2),
              "kl_threshold": ("KL threshold", " nats", 2),
              "kl_frames_above": ("training-appearance frames above the KL threshold", "", 0),
              "imagined_recoveries": ("pushes recovered in imagination", "", 0),
              "real_recoveries": ("pushes recovered in the simulator", "", 0), "pushes": ("pushes", "", 0),
              "predicted_collisions": ("predicted collisions", "", 0), "driving_score": ("driving score", "", 2),
              "replay_frames_matched": ("decoded frames equal to the export's", "", 0)}
    cells = []
    for k in s["headline"]:
        if k in labels:
            name, unit, digits = labels[k]
            cells.append(f"<div>{esc(name)}<b>{page.num('summary.headline.' + k, digits, unit=unit)}</b></div>")
    items = []
    # findings come most serious first; every safety failure is shown, of the other findings at
    # most SUMMARY_PER_SECTION per section (the rest are counted) keep the summary on one screen
    for (sid, severity), group in groupby(s["findings"], key=lambda f: (f["section"], f["severity"])):
        found = list(group)
        title = esc(report["sections"][sid]["title"].split(":")[0]) if sid in report["sections"] else sid
        link = f'<a href="#{esc(sid)}">{title}</a>: '
        if severity == "safety":
            items += [_safety_item(link + esc(f["text"])) for f in found]
            continue
        items += [f"<li>{link}{esc(f['text'])}</li>" for f in found[:SUMMARY_PER_SECTION]]
        if len(found) > SUMMARY_PER_SECTION:
            items.append(f"<li>{link}… and {len(found) - SUMMARY_PER_SECTION} more in the section</li>")
    items = "".join(items)
    verdict = (f"<p>{page.num('summary.flags')} finding(s) below, most serious first, "
               f"{page.num('summary.headline.safety_failures')} of them closed-loop safety failures; each links "
               "to its section.</p>" if s["findings"] else '<p class="ok">No threshold crossed in any section.</p>')
    return (f'<section id="summary"><h2>Summary of findings</h2>{verdict}<div class="headline">{"".join(cells)}</div>'
            f'<ul class="flags">{items}</ul></section>')


def render_html(report: dict, media: dict) -> str:
    page = Page(report)
    secs = report["sections"]
    nav = " · ".join(f'<a href="#{sid}">{esc(secs[sid]["title"].split(":")[0])}</a>'
                     for sid in SECTION_ORDER if sid in secs)
    body = "".join(_section(secs[sid], media.get(sid, {}), page) for sid in SECTION_ORDER if sid in secs)
    drives = _table(["drive", "source", "frames", "held-out appearance"],
                    [[esc(d["name"]), esc(d["source"]), page.num(f"drives.{i}.frames"),
                      page.num(f"drives.{i}.heldout_appearance")] for i, d in enumerate(report["drives"])],
                    n=f"{len(report['drives'])} drives")
    skipped = "".join(f'<p class="na">Skipped: {esc(x)}</p>' for x in report.get("skipped_drives", []))
    how = ("the episode of the bundle " + esc(report["bundle"]) + ", re-loaded (recorded) or re-driven (fresh) and "
           "replayed under its logged actions." if report.get("bundle") else
           "fresh expert drives on evaluation seeds (never used in training) or the drives of --data, each also "
           "re-rendered under the held-out appearances.")
    choice = report.get("decoder_choice") or {}
    decoder = esc(report["decoder"]) + (f" ({esc(choice['folder'])})" if choice.get("folder") else "")
    return (
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>wmgen safety report — {esc(Path(report['checkpoint']).name)}</title><style>{_CSS}</style></head><body>"
        f"<header><h1>wmgen safety-inspection report</h1><p>checkpoint {esc(report['checkpoint'])} · mode "
        f"{esc(report['mode'])} · decoder {decoder} · built in {page.num('wall_s', 0)} s</p></header>"
        f"<main><nav>{nav}</nav>{_summary(report, page)}"
        f'<section id="drives"><h2>Drives inspected</h2><p class="method">Method: {how}</p>'
        f"{drives}{skipped}</section>{body}</main></body></html>\n"
    )


def write_html(path: str | Path, report: dict, media: dict) -> None:
    atomic_write_text(path, render_html(report, media))

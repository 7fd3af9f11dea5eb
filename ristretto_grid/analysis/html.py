"""One self-contained HTML page per results report: text, tables, embedded figures, provenance.

A report folder (``report.md`` with its figures, as ``study``, ``compare --report`` and the
nightly write it) or a set of figures (``plot``) becomes one ``.html`` file that opens in any
browser without the folder beside it: every PNG is embedded as a ``data:`` URI, the Markdown
(headings, paragraphs, pipe tables, lists, code) is rendered with markdown-it, and a last
section lists the store's provenance (code version, creation time, host, grid, package
versions, BLAS builds, the sweeps that wrote it).
"""
from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import re
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;
color:#1d1d1f;line-height:1.45}
h1{border-bottom:2px solid #444;padding-bottom:.2em}h2{margin-top:1.8em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:1em 0;font-size:.9em}th,td{border:1px solid #bbb;padding:.25em .6em;
text-align:left;vertical-align:top}th{background:#eee}tr:nth-child(even) td{background:#fafafa}
img{max-width:100%;height:auto;border:1px solid #ddd;margin:.5em 0}code{background:#f2f2f2;padding:0 .2em}
pre{background:#f6f6f6;padding:.6em;overflow-x:auto}.prov td:first-child{font-weight:600;white-space:nowrap}
.note{color:#666;font-size:.85em}
"""

_IMG_MD = re.compile(r"!\[([^\]]*)\]\(([^)\s]+)\)")


def data_uri(path: Path) -> str:
    """``data:image/png;base64,...`` of a PNG (or SVG) file."""
    mime = "image/svg+xml" if path.suffix.lower() == ".svg" else "image/png"
    return f"data:{mime};base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def _markdown(text: str) -> str:
    from markdown_it import MarkdownIt   # local: only the HTML reports render Markdown

    return MarkdownIt("commonmark", {"html": False}).enable("table").render(text)


def embed_images(md_text: str, base_dir: Path) -> Tuple[str, List[str]]:
    """``md_text`` with every local image replaced by its data URI; the images not found."""
    missing: List[str] = []

    def repl(m: "re.Match[str]") -> str:
        alt, target = m.group(1), m.group(2)
        if target.startswith(("data:", "http:", "https:")):
            return m.group(0)
        path = (base_dir / target)
        if not path.is_file():
            missing.append(target)
            return f"*(figure {target} missing)*"
        return f"![{alt}]({data_uri(path)})"

    return _IMG_MD.sub(repl, md_text), missing


def _short(v: Any, limit: int = 400) -> str:
    s = v if isinstance(v, str) else json.dumps(v, default=str)
    return s if len(s) <= limit else s[:limit] + " ..."


def provenance_rows(attrs: Mapping[str, Any]) -> List[Tuple[str, str]]:
    """(label, value) rows of a store's provenance, from its attributes."""
    rows: List[Tuple[str, str]] = []
    for key, label in (("title", "store"), ("code_version", "code version"), ("code_dirty", "uncommitted changes"),
                       ("created", "created"), ("host", "host")):
        if key in attrs:
            rows.append((label, str(attrs[key])))
    grid = attrs.get("grid")
    if isinstance(grid, Mapping):
        rows.append(("grid", f"{grid.get('name', '?')}: axes {_short(grid.get('axes', []))}; "
                             f"overrides {_short(grid.get('overrides', []))}"))
    pk = attrs.get("package_versions")
    if isinstance(pk, Mapping):
        rows.append(("package versions", ", ".join(f"{k} {v}" for k, v in pk.items())))
    tp = attrs.get("threadpools")
    if isinstance(tp, list):
        rows.append(("BLAS / thread pools", "; ".join(
            f"{t.get('internal_api', '?')} {t.get('version', '')} ({t.get('num_threads', '?')} threads)"
            for t in tp if isinstance(t, Mapping))))
    hist = attrs.get("history")
    if isinstance(hist, list) and hist:
        rows.append(("sweeps", f"{len(hist)}: " + "; ".join(_short(h, 160) for h in hist[-3:])))
    base = attrs.get("baseline")
    if base:
        rows.append(("baseline", _short(base)))
    return rows


def _provenance_html(stores: Sequence[Tuple[str, Mapping[str, Any]]]) -> str:
    parts = ["<h2>Provenance</h2>"]
    for name, attrs in stores:
        rows = provenance_rows(attrs)
        if name:
            parts.append(f"<h3>{html.escape(name)}</h3>")
        if not rows:
            parts.append("<p class='note'>(the store holds no provenance attributes)</p>")
            continue
        parts.append("<table class='prov'>" + "".join(
            f"<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>" for k, v in rows) + "</table>")
    return "\n".join(parts)


def page(title: str, body_html: str, stores: Sequence[Tuple[str, Mapping[str, Any]]] = ()) -> str:
    """A complete HTML document: ``body_html``, then the provenance of ``stores``."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    prov = _provenance_html(stores) if stores else ""
    return ("<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
            f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>\n"
            f"{body_html}\n{prov}\n<p class='note'>One self-contained page written by ristretto_grid "
            f"({stamp}); every figure is embedded.</p>\n</body></html>\n")


def markdown_page(md_text: str, base_dir: Any, stores: Sequence[Tuple[str, Mapping[str, Any]]] = (),
                  title: Optional[str] = None) -> str:
    """The HTML page of a Markdown report whose images are relative to ``base_dir``."""
    text, missing = embed_images(md_text, Path(base_dir))
    if missing:
        raise FileNotFoundError(f"{base_dir}: the report's figures {', '.join(missing)} are missing")
    first = next((ln[2:].strip() for ln in md_text.splitlines() if ln.startswith("# ")), "report")
    return page(title or first, _markdown(text), stores)


def write_report_html(report_md: Any, attrs: Any = None, title: Optional[str] = None,
                      out: Any = None, stores: Optional[Sequence[Tuple[str, Mapping[str, Any]]]] = None) -> Path:
    """Write ``report.html`` beside ``report_md`` (or at ``out``); ``attrs``: the store's attributes
    (or ``stores``: several (name, attrs) pairs, e.g. the new store and its baseline)."""
    md = Path(report_md)
    target = Path(out) if out else md.with_suffix(".html")
    prov = list(stores) if stores is not None else ([("", dict(attrs))] if attrs else [])
    target.write_text(markdown_page(md.read_text(), md.parent, prov, title))
    return target


def figures_page(figures: Mapping[str, Any], attrs: Mapping[str, Any], title: str,
                 intro: str = "", skipped: Iterable[str] = ()) -> str:
    """One page of ``figures`` (name -> PNG path) with the store's provenance."""
    body = [f"<h1>{html.escape(title)}</h1>"]
    if intro:
        body.append(_markdown(intro))
    for name, path in figures.items():
        p = Path(path)
        body.append(f"<h2>{html.escape(name)}</h2><img alt='{html.escape(name)}' src='{data_uri(p)}'>")
    skipped = list(skipped)
    if skipped:
        body.append("<h2>Skipped</h2><ul>" + "".join(f"<li>{html.escape(s)}</li>" for s in skipped) + "</ul>")
    return page(title, "\n".join(body), [("", attrs)])

"""The documentation site: built with warnings as errors, every internal link and image
resolving, and three pages plus the one-page HTML reports opened in headless Chromium.

The build (``python3 -m sphinx -W --keep-going -b html docs OUT``) regenerates the configuration
and command references, writes the example stores with the fake runner and executes the example
notebooks. Chromium is Debian's ``chromium``, installed with apt when missing (as root; otherwise
the browser test is skipped with the reason). ``RISTRETTO_SCREENSHOTS=DIR`` keeps the screenshots;
``RISTRETTO_DOCS_BUILT=DIR`` checks an existing build (``DIR/html``, made by the command above with
``DIR/html`` as its output) instead of building.
"""
from __future__ import annotations

import html.parser
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import unquote, urlsplit

import numpy as np
import pytest

pytest.importorskip("sphinx")
pytest.importorskip("myst_nb")

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--allow-file-access-from-files", "--hide-scrollbars"]
PAGES = ("index.html", "reference/config.html", "examples/analysis.html")


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    if os.environ.get("RISTRETTO_DOCS_BUILT"):
        return Path(os.environ["RISTRETTO_DOCS_BUILT"]) / "html"
    out = tmp_path_factory.mktemp("docs")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    env.pop("RISTRETTO_DOCS_EXECUTE", None)
    cmd = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", "-d", str(out / "doctrees"),
           str(DOCS), str(out / "html")]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=840)
    print(f"\ndocs build: {time.perf_counter() - t0:.0f} s ({' '.join(cmd[1:])})")
    warnings = [ln for ln in r.stderr.splitlines() if re.search(r"WARNING|ERROR", ln) and "IPKernelApp" not in ln]
    assert r.returncode == 0 and not warnings, "\n".join(warnings or r.stderr.splitlines()[-30:])
    return out / "html"


class _Refs(html.parser.HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.refs, self.ids, self.images = [], set(), []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "id" in a:
            self.ids.add(a["id"])
        for key in ("href", "src"):
            if a.get(key):
                self.refs.append((tag, a[key]))
        if tag == "img":
            self.images.append(a.get("src", ""))


def _parse(path: Path) -> _Refs:
    p = _Refs()
    p.feed(path.read_text(errors="replace"))
    return p


def test_every_internal_link_and_image_resolves(site):
    pages = sorted(site.rglob("*.html"))
    parsed = {p: _parse(p) for p in pages}
    broken = []
    for page, refs in parsed.items():
        for tag, ref in refs.refs:
            u = urlsplit(ref)
            if u.scheme or ref.startswith(("//", "mailto:", "javascript:")):
                continue
            target = page if not u.path else (page.parent / unquote(u.path)).resolve()
            if not target.exists():
                broken.append(f"{page.relative_to(site)}: {ref}")
            elif u.fragment and target.suffix == ".html" and tag == "a":
                ids = parsed[target].ids if target in parsed else _parse(target).ids
                if unquote(u.fragment) not in ids:
                    broken.append(f"{page.relative_to(site)}: {ref} (no such anchor)")
    assert not broken, "\n".join(broken[:40])
    assert len(pages) > 30


def test_references_and_examples_are_in_the_site(site):
    from ristretto_grid.schema_doc import key_docs

    config = (site / "reference" / "config.html").read_text()
    for k in key_docs()[0]:
        assert k.key in config, k.key
    commands = (site / "reference" / "commands.html").read_text()
    for name in ("simulate", "sweep", "study", "plot", "--report-only", "--html"):
        assert name in commands
    for nb in ("analysis", "study", "budget", "controllers", "lwe"):
        refs = _parse(site / "examples" / f"{nb}.html")
        figures = [s for s in refs.images if s.endswith(".png") or s.startswith("data:image/png")]
        assert figures, f"examples/{nb}: no figure"
    findings = sorted(p.stem for p in (DOCS / "findings").glob("*.md"))
    assert findings and all((site / "findings" / f"{f}.html").exists() for f in findings)


def _chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe:
        return exe
    if os.geteuid() != 0:
        pytest.skip("chromium is not installed and this is not root (apt-get install chromium)")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for step in (["apt-get", "install", "-y", "-q", "chromium"], ["apt-get", "update", "-q"],
                 ["apt-get", "install", "-y", "-q", "chromium"]):
        subprocess.run(step, env=env, capture_output=True, timeout=600)
        exe = shutil.which("chromium")
        if exe:
            return exe
    pytest.skip("chromium could not be installed with apt-get")


def _run_chromium(exe: str, *args: str, timeout: float = 120) -> str:
    with tempfile.TemporaryDirectory(prefix="chromium-") as profile:
        r = subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
                           capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


CHECKER = """<!DOCTYPE html><html><body><pre id="result">pending</pre>
<script>
const pages = %s; const out = {}; let left = pages.length;
for (const src of pages) {
  const f = document.createElement('iframe'); f.width = 1280; f.height = 1600;
  f.onload = () => {
    const d = f.contentDocument;
    if (!d) { out[src] = {error: 'no access'}; }
    else {
      const imgs = Array.from(d.images);
      out[src] = {images: imgs.length, text: d.body ? d.body.innerText.trim().length : 0,
                  broken: imgs.filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.src.slice(0, 120))};
    }
    if (--left === 0) document.getElementById('result').textContent = JSON.stringify(out);
  };
  f.src = src; document.body.appendChild(f);
}
</script></body></html>"""


def _blank(png: Path) -> float:
    """Fraction of the screenshot's pixels that are not background white."""
    import matplotlib.image as mpimg

    a = mpimg.imread(str(png))[..., :3]
    return float(np.mean(np.abs(a - 1.0).sum(axis=-1) > 0.1))


@pytest.fixture(scope="module")
def reports(site, tmp_path_factory):
    """The one-page HTML reports of the example stores: study --report-only --html and plot --html."""
    stores = site.parent / "example-stores"
    out = tmp_path_factory.mktemp("reports")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    for args in (["study", "--report-only", str(stores / "study.zarr"), "--out", str(out / "study"), "--no-fourier",
                  "--html"],
                 ["plot", str(stores / "smoke.zarr"), "--out", str(out / "plot"), "--no-fourier", "--html"]):
        r = subprocess.run([sys.executable, "-m", "ristretto_grid.cli", *args], env=env, capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
    pages = [out / "study" / "report.html", out / "plot" / "figures.html"]
    for p in pages:
        text = p.read_text()
        assert "Provenance" in text and "data:image/png;base64," in text and 'src="figures/' not in text
    return pages


def test_pages_render_in_headless_chromium(site, reports):
    exe = _chromium()
    shots = Path(os.environ.get("RISTRETTO_SCREENSHOTS") or tempfile.mkdtemp(prefix="ristretto-shots-"))
    shots.mkdir(parents=True, exist_ok=True)
    targets = [site / p for p in PAGES] + list(reports)
    checker = site.parent / "checker.html"
    checker.write_text(CHECKER % json.dumps([t.as_uri() for t in targets]))
    dom = _run_chromium(exe, "--virtual-time-budget=20000", "--dump-dom", checker.as_uri())
    m = re.search(r'<pre id="result">(.*?)</pre>', dom, re.S)
    assert m and m.group(1) != "pending", dom[-2000:]
    result = json.loads(html.unescape(m.group(1)))
    for t in targets:
        r = result[t.as_uri()]
        assert "error" not in r, (t, r)
        assert r["text"] > 200, (t, r)                   # not an empty page
        assert not r["broken"], (t, r["broken"])         # every image decoded
    assert result[(site / "examples/analysis.html").as_uri()]["images"] >= 7
    assert all(result[t.as_uri()]["images"] >= 3 for t in reports)
    for t in targets:
        png = shots / (str(t.relative_to(site)) if site in t.parents else f"report-{t.parent.name}-{t.name}")\
            .replace("/", "_").replace(".html", ".png")
        _run_chromium(exe, "--window-size=1280,1600", "--virtual-time-budget=10000", f"--screenshot={png}", t.as_uri())
        assert png.stat().st_size > 10_000, png
        assert _blank(png) > 0.02, (png, "the screenshot is (nearly) blank")
    print(f"\nscreenshots in {shots}")

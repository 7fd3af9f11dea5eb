"""Sphinx extension of the ristretto_grid docs: generated pages, example stores, link hygiene.

At ``builder-inited`` it writes, under ``docs/_generated/`` (not committed):
- ``config-keys.md``: every key of the run schema with its default, unit and meaning
  (:mod:`ristretto_grid.schema_doc`, read from ``config.py``), and ``groups.md``: the group
  options of ``conf/``;
- ``commands.md``: every subcommand of ``ristretto-grid`` from its argparse parser;
- ``figures/``: the loop and acquisition-sequence diagrams;
and the small stores of the executed examples (``docs/_build/example-stores/``, passed to
the notebooks in ``RISTRETTO_*_STORE``), and copies ``pipelines/notebooks/*.ipynb`` into
``docs/examples/`` so that myst-nb executes them.

At ``source-read`` a Markdown link to a file of the repository outside ``docs/`` (a module,
a script, a folder) becomes its path in code font, so pages written for the repository (the
findings) build without broken links.
"""
from __future__ import annotations

import argparse
import io
import os
import re
import shutil
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any, List

DOCS = Path(__file__).resolve().parents[1]
ROOT = DOCS.parent
GEN = DOCS / "_generated"


def _cell(v: Any) -> str:
    s = str(v).replace("|", "\\|").replace("\n", " ")
    return s


def _default(v: Any) -> str:
    if isinstance(v, str) and v.startswith("("):
        return v
    if isinstance(v, float):
        return f"`{v:g}`"
    if isinstance(v, list) and len(str(v)) > 48:
        return f"`{str(v)[:45]}...]`"
    return f"`{'null' if v is None else v}`"


def config_markdown() -> str:
    from ristretto_grid.schema_doc import group_options, key_docs

    keys, sections = key_docs()
    out: List[str] = []
    for sec, text in sections:
        rows = [k for k in keys if k.section == sec]
        if not rows:
            continue
        out += [f"### `{sec}`" if sec else "### Top-level keys", ""]
        if text and sec:
            out += [_cell(text), ""]
        out += ["| key | default | unit | meaning |", "|---|---|---|---|"]
        for k in rows:
            out.append(f"| `{k.key}` | {_cell(_default(k.default))} | {_cell(k.unit)} | {_cell(k.text)} |")
        out.append("")
    return "\n".join(out)


def groups_markdown() -> str:
    from ristretto_grid.schema_doc import group_options

    out: List[str] = []
    for group, rows in group_options().items():
        out += [f"### `{group}=`", "", "| option | what it is | keys it sets |", "|---|---|---|"]
        for name, head, keys in rows:
            shown = ", ".join(f"`{k}`" for k in keys[:8]) + (f" (+{len(keys) - 8})" if len(keys) > 8 else "")
            out.append(f"| `{name}` | {_cell(head)} | {shown} |")
        out.append("")
    return "\n".join(out)


def commands_markdown() -> str:
    from ristretto_grid.cli import build_parser

    os.environ["COLUMNS"] = "100"
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {a.dest: a.help for a in sub._choices_actions}
    out = ["## `ristretto-grid`", "", "```text", parser.format_help().rstrip(), "```", ""]
    for name, p in sub.choices.items():
        out += [f"## `{name}`", "", _cell(helps.get(name) or ""), "", "```text", p.format_help().rstrip(), "```", ""]
    return "\n".join(out)


def diagrams(folder: Path) -> None:
    """The XAO loop and the acquisition sequence, drawn with matplotlib."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

    folder.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(10, 5.0))
    ax.set_xlim(0, 10)
    ax.set_ylim(0, 5.0)
    ax.axis("off")
    boxes = {
        "atm": (0.2, 3.4, "atmosphere\n(frozen flow, DAR)\n+ LWE, vibrations"),
        "dm": (2.6, 3.4, "HODM 41x41\n+ LODM (offload)"),
        "split": (5.0, 3.4, "residual OPD\n(per wavelength row)"),
        "rwfs": (7.4, 3.9, "R-WFS 1600 nm\npyramid"),
        "bwfs": (7.4, 2.75, "B-WFS 925 nm\nZernike pi/8"),
        "rec": (7.4, 1.35, "reconstructors\nmodal (KL)"),
        "ctl": (4.6, 1.35, "controller\nintegrator | predictive\n+ delay 1-2 frames"),
        "piaan": (2.2, 0.25, "PIAA-Nuller\n7-fiber IFU"),
        "out": (0.2, 1.35, "rho_star, rho_planet\nper fiber and wavelength"),
    }
    w, h = 2.1, 0.8
    for key, (x, y, text) in boxes.items():
        colour = {"rwfs": "#fde2c8", "bwfs": "#d6e4fb", "piaan": "#e3f4d7", "out": "#e3f4d7"}.get(key, "#eeeeee")
        ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.05", fc=colour, ec="#444444"))
        ax.text(x + w / 2, y + h / 2, text, ha="center", va="center", fontsize=8.5)

    def arrow(a, b, label="", rad=0.0):
        ax.add_patch(FancyArrowPatch(a, b, arrowstyle="-|>", mutation_scale=12, color="#333333",
                                     connectionstyle=f"arc3,rad={rad}"))
        if label:
            ax.text((a[0] + b[0]) / 2, (a[1] + b[1]) / 2 + 0.08, label, fontsize=7.5, ha="center", color="#333")

    arrow((2.3, 3.8), (2.6, 3.8))
    arrow((4.7, 3.8), (5.0, 3.8))
    arrow((7.1, 3.95), (7.4, 4.25))
    arrow((7.1, 3.65), (7.4, 3.15))
    arrow((8.45, 3.9), (8.45, 3.6))
    arrow((8.45, 2.75), (8.45, 2.2), "slopes")
    arrow((7.4, 1.75), (6.7, 1.75), "modes")
    arrow((5.65, 2.15), (3.9, 3.4), "DM commands", rad=0.0)
    arrow((5.4, 3.4), (3.3, 1.05), "science rows", rad=0.0)
    arrow((2.2, 0.65), (1.25, 1.35))
    ax.set_title("The frame loop: one step of control/loop.py per frame (1/rate_hz)", fontsize=10)
    fig.tight_layout()
    fig.savefig(folder / "xao-loop.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(10, 3.2))
    spans = [(0.0, 0.03, 0.0, "#fdd0a2", "modulated pyramid (bootstrap_s)", "above"),
             (0.03, 0.1, 0.0, "#fd8d3c", "unmodulated, all modes", "in"),
             (0.1, 0.2, 0.0, "#e6550d", "unmodulated: modes 101-N", "in"),
             (0.1, 0.2, 1.0, "#3182bd", "Zernike: modes 1-100 (after its gate)", "in"),
             (0.12, 0.2, 2.0, "#74c476", "long-exposure statistics", "in")]
    for t0, t1, row, colour, text, where in spans:
        ax.barh(row, t1 - t0, left=t0, color=colour, edgecolor="#333333", height=0.6)
        if where == "in":
            ax.text((t0 + t1) / 2, row, text, ha="center", va="center", fontsize=8)
        else:
            ax.text(t0 + 0.001, row - 0.42, text, ha="left", va="bottom", fontsize=8)
    for t, text, ha in ((0.03, "R-WFS hand-over gate\n(rwfs_min_optical_gain)", "center"),
                        (0.1, "t_switch_s ", "right"), (0.12, " t_converged_s (+20 ms)", "left")):
        ax.axvline(t, color="#555555", lw=0.8, ls="--")
        ax.text(t, 2.45, text, fontsize=7.5, ha=ha, va="top")
    ax.set_yticks([0, 1, 2], ["R-WFS", "B-WFS", "science"])
    ax.set_xlabel("time in the run [s] (defaults; the run goes on to duration_s: 0.5 s at quick, 5 s at paper)")
    ax.set_ylim(-0.8, 3.1)
    ax.set_xlim(0, 0.2)
    ax.invert_yaxis()
    ax.set_title("Acquisition sequence (control/sequence.py); a loss of lock restarts from the modulated "
                 "bootstrap", fontsize=9)
    fig.tight_layout()
    fig.savefig(folder / "acquisition.png", dpi=110)
    plt.close(fig)


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists() or path.read_text() != text:
        path.write_text(text)


def generate(app: Any) -> None:
    _write(GEN / "config-keys.md", config_markdown())
    _write(GEN / "groups.md", groups_markdown())
    _write(GEN / "commands.md", commands_markdown())
    diagrams(GEN / "figures")
    examples = DOCS / "examples"
    for nb in sorted((ROOT / "pipelines" / "notebooks").glob("*.ipynb")):
        target = examples / nb.name
        if not target.exists() or target.read_bytes() != nb.read_bytes():
            shutil.copyfile(nb, target)
    if app.config.nb_execution_mode == "off":
        return
    from example_stores import write_example_stores

    stores = write_example_stores(Path(app.outdir).parent / "example-stores")
    os.environ["RISTRETTO_STORE"] = str(stores["smoke"])
    os.environ["RISTRETTO_BASELINE"] = str(stores["smoke"])
    for name, path in stores.items():
        os.environ[f"RISTRETTO_{name.upper()}_STORE"] = str(path)


_LINK = re.compile(r"(?<!!)\[([^\]]+)\]\(([^)\s]+)\)")


def _outside_links(app: Any, docname: str, source: List[str]) -> None:
    here = (DOCS / docname).parent

    def fix(m: "re.Match[str]") -> str:
        text, target = m.group(1), m.group(2)
        if re.match(r"^[a-z]+:", target) or target.startswith("#"):
            return m.group(0)
        path = (here / target.split("#")[0]).resolve()
        inside = DOCS in path.parents and path.suffix in (".md", ".ipynb", ".png", ".svg") and path.exists()
        if inside:
            return m.group(0)
        shown = os.path.relpath(path, ROOT) if ROOT in path.parents or path == ROOT else target
        return text if text.strip("`") == shown.rstrip("/") else f"{text} (`{shown}`)"

    source[0] = _LINK.sub(fix, source[0])


_ROLE = re.compile(r":[\w:.-]+:(`[^`]*`)")


def _docstring_problems(text: str) -> bool:
    """Whether docutils reports a warning or error on a docstring (Sphinx roles read as literals)."""
    from docutils import nodes
    from docutils.core import publish_doctree

    plain = _ROLE.sub(lambda m: "`" + m.group(1) + "`", text)
    tree = publish_doctree(plain, settings_overrides={"report_level": 5, "halt_level": 5,
                                                     "warning_stream": io.StringIO()})
    return (any(int(m["level"]) >= 2 for m in tree.findall(nodes.system_message))
            or any(True for _ in tree.findall(nodes.problematic)))


def _safe_docstring(app: Any, what: str, name: str, obj: Any, options: Any, lines: List[str]) -> None:
    """A docstring that is not valid reStructuredText (free-form plain text) is shown as written,
    in a literal block, instead of failing the warnings-as-errors build."""
    if lines and _docstring_problems("\n".join(lines)):
        lines[:] = ["::", ""] + ["    " + ln for ln in lines] + [""]


def setup(app: Any) -> dict:
    app.connect("builder-inited", generate)
    app.connect("source-read", _outside_links)
    app.connect("autodoc-process-docstring", _safe_docstring)
    return {"parallel_read_safe": True, "parallel_write_safe": True}

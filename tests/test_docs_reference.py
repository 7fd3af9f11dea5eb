"""The generated references of the documentation, and the one-page HTML reports.

Fast checks without Sphinx: every key of the run schema has a text (read from config.py), the
configuration and command references list every key and subcommand, and an HTML report embeds
its figures and the store's provenance. The built site itself is tested in tests/test_docs.py.
"""
from __future__ import annotations

import base64
import dataclasses
import sys
from pathlib import Path

import pytest

from ristretto_grid import config as C
from ristretto_grid import schema_doc as D

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "docs" / "_ext"))


def test_every_schema_key_has_documentation():
    missing = D.undocumented()
    assert not missing, ("schema keys without a comment in ristretto_grid/config.py (add a trailing "
                         f"'# meaning [unit]' on the key's line): {missing}")


def test_key_docs_cover_every_leaf_of_the_schema_with_defaults_and_units():
    keys, _ = D.key_docs()
    names = [k.key for k in keys]
    assert len(names) == len(set(names))
    assert set(names) == set(C._dataclass_leaves(C.RunConfig))
    by = {k.key: k for k in keys}
    assert by["xao.rate_hz"].default == 4000.0 and by["xao.rate_hz"].unit == "Hz"
    assert by["condition.seeing_arcsec"].unit == "arcsec"
    assert by["xao.bwfs.detector.flux_photons_per_ms"].default == 1.3e5      # BWFSConfig's own factory
    assert by["xao.bwfs.detector.flux_photons_per_ms"].unit == "photons/ms"
    assert by["atmosphere.heights_m"].default[0] == 30.0                      # filled by conf/atmosphere/
    assert by["xao.bwfs.type"].text == by["xao.rwfs.type"].text != ""         # inherited from WFSConfig
    assert "ideal_sensor" in by["ablation.ideal_sensor"].text                 # from the class docstring


def test_a_key_without_comment_is_reported():
    @dataclasses.dataclass
    class Block:
        documented: float = 1.0     # a meaning [m]
        # a block comment above the key
        above: int = 2
        bare: int = 3

    texts = D._field_comments(Block)
    assert texts == {"documented": "a meaning [m]", "above": "a block comment above the key"}
    assert D._text(Block, "bare") == ""


def test_generated_references_list_every_key_group_option_and_command():
    import ristretto_docs as R
    from ristretto_grid.cli import build_parser

    text = R.config_markdown()
    for k in D.key_docs()[0]:
        assert f"| `{k.key}` |" in text
    groups = R.groups_markdown()
    for option in ("`p90`", "`paper`", "`baseline`", "`smoke`", "`slurm`", "`petal`"):
        assert option in groups
    commands = R.commands_markdown()
    sub = next(a for a in build_parser()._actions if hasattr(a, "choices") and isinstance(a.choices, dict))
    for name in sub.choices:
        assert f"## `{name}`" in commands
    assert "--report-only" in commands and "--html" in commands


def _png(path: Path) -> Path:
    # a 1x1 PNG
    path.write_bytes(base64.b64decode(
        "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mP8z8BQDwAEhQGAhKmMIQAAAABJRU5ErkJggg=="))
    return path


def test_report_html_embeds_figures_tables_and_provenance(tmp_path):
    from ristretto_grid.analysis import html as H

    (tmp_path / "figures").mkdir()
    _png(tmp_path / "figures" / "a.png")
    md = tmp_path / "report.md"
    md.write_text("# Report X\n\ntext\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n![a](figures/a.png)\n")
    attrs = {"code_version": "v1-2-gabc", "created": "2026-01-01", "package_versions": {"numpy": "2.0"},
             "grid": {"name": "smoke", "axes": [], "overrides": []}}
    page = H.write_report_html(md, attrs).read_text()
    assert "<title>Report X</title>" in page and "<table>" in page and "<td>1</td>" in page
    assert "data:image/png;base64," in page and "figures/a.png" not in page
    assert "v1-2-gabc" in page and "numpy 2.0" in page and "smoke" in page
    md.write_text("# R\n\n![b](figures/missing.png)\n")
    with pytest.raises(FileNotFoundError, match="missing.png"):
        H.write_report_html(md, attrs)

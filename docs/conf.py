"""Sphinx configuration of the ristretto_grid documentation (Sphinx + MyST + myst-nb).

Build: ``python3 -m sphinx -W --keep-going -b html docs docs/_build/html`` (tests/test_docs.py
runs it and opens the pages in headless Chromium). The configuration and command references are
generated from ``ristretto_grid/config.py`` and ``ristretto_grid/cli.py``, the example notebooks
run on small stores written with the fake runner (``_ext/ristretto_docs.py``).
"""
import os
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(DOCS / "_ext"))
# the notebooks' kernels import this tree's package, whatever is installed
os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep)
                                                          if p and p != "."])

project = "ristretto_grid"
author = "the RISTRETTO simulation team"
try:
    from ristretto_grid.grid.provenance import code_version
    release = code_version()[0]
except Exception:   # a docs build outside a git checkout
    release = "0.1.0"

extensions = [
    "myst_nb",
    "sphinx.ext.autodoc",
    "sphinx.ext.viewcode",
    "ristretto_docs",
]
source_suffix = {".md": "myst-nb", ".ipynb": "myst-nb", ".rst": "restructuredtext"}
exclude_patterns = ["_build", "**/_generated", "Thumbs.db", ".DS_Store", "**.ipynb_checkpoints", "jupyter_execute"]
myst_enable_extensions = ["colon_fence", "dollarmath", "deflist"]
myst_heading_anchors = 3
# RISTRETTO_DOCS_EXECUTE=off: a quick build without running the examples (their pages show the code only)
nb_execution_mode = os.environ.get("RISTRETTO_DOCS_EXECUTE", "force")
nb_execution_timeout = 300
nb_execution_raise_on_error = True
nb_execution_show_tb = True
nb_merge_streams = True
autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": False}
autodoc_member_order = "bysource"
autodoc_typehints = "none"
autodoc_mock_imports = ["astro_p3", "P3"]
html_theme = "furo"
html_title = "ristretto_grid"
html_static_path = ["_static"]
html_last_updated_fmt = None
# the generated references are included below a page title: their headings start at H2 / H3
suppress_warnings = ["mystnb.unknown_mime_type", "myst.header"]

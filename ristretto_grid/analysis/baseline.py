"""The blessed baseline of a regression grid: a committed copy of a results store.

``bless(store)`` (``ristretto-grid bless STORE``) copies a finished store to
``results/baselines/<name>.zarr`` (``name`` defaults to the store's grid name, e.g.
``nightly``) and records its provenance twice: in the copy's attribute ``baseline`` and in
``results/baselines/<name>.json`` beside it (readable in a diff), with the previous
blessings kept under ``history``:

``blessed_by``    the user (and ``git config user.name`` when set)
``blessed_at``    UTC time, ISO 8601
``code_version``  ``git describe --always --dirty`` of the code that blesses
``store_code_version``  the code version that computed the store (its attribute)
``source_store``  absolute path of the store that was copied, its ``created`` and ``host``
``message``       why (``--message``)
``runs``          counts by status

The copy replaces the previous baseline only once it is complete (written beside it, then
renamed), so an interrupted bless leaves the old baseline in place.  A store that a sweep
is writing, or that has runs not done, is refused (``allow_incomplete`` overrides the latter).
"""
from __future__ import annotations

import getpass
import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import xarray as xr

from .. import record as rrec
from ..grid.lock import describe, is_stale, read_lock
from ..grid.provenance import code_version, now_iso
from ..grid.store import Store, _quiet, consolidate, open_store
from ..tolerances import Tolerances, invalid_values

BASELINES_DIR = Path("results") / "baselines"
#: The committed baseline must stay small (the repository carries it).
SIZE_LIMIT_BYTES = 2 * 1024 * 1024


class BlessError(RuntimeError):
    """The store cannot be blessed (the message says why)."""


def baseline_path(name: str, directory: Any = BASELINES_DIR) -> Path:
    return Path(directory) / f"{name}.zarr"


def resolve_baseline(arg: Any, directory: Any = BASELINES_DIR) -> Path:
    """``arg`` as a path when it exists, else the baseline of that name (``nightly``)."""
    p = Path(arg)
    if p.exists():
        return p
    cand = baseline_path(str(arg), directory)
    return cand if cand.exists() else p


def tree_bytes(path: Any) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def _user() -> str:
    try:
        user = getpass.getuser()
    except (OSError, KeyError):   # no login name (containers)
        user = os.environ.get("USER", "unknown")
    try:
        name = subprocess.run(["git", "config", "user.name"], capture_output=True, text=True,
                              timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        name = ""
    return f"{name} ({user})" if name and name != user else user


def read_provenance(name: str, directory: Any = BASELINES_DIR) -> Optional[Dict[str, Any]]:
    p = Path(directory) / f"{name}.json"
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        return None


def bless(store: Any, name: Optional[str] = None, directory: Any = BASELINES_DIR, message: str = "",
          allow_incomplete: bool = False, compact: bool = True) -> Dict[str, Any]:
    """Make ``store`` the baseline ``name``; returns its provenance (with ``path`` and ``bytes``).

    ``compact``: write the copy with one chunk per variable instead of one per run and
    variable (a tenth of the files to commit; read exactly like the original, which is
    checked), without the image variables (:data:`IMAGE_DIMS`: the PSFs and the 2-D PSD, about
    95 % of a nightly's bytes, which ``compare`` never reads; their names go to the provenance's
    ``dropped_variables``), else copy the store's files as they are.
    """
    src = Path(store).resolve()
    st = Store.open(src, mode="r")
    info = read_lock(src)
    if info is not None and not is_stale(info):
        raise BlessError(f"a sweep is writing {src} ({describe(info)}): bless it when it has finished")
    statuses = st.statuses()
    counts = {s: statuses.count(s) for s in rrec.STATUSES}
    not_done = len(statuses) - sum(counts.values())
    if not_done and not allow_incomplete:
        raise BlessError(f"{src} has {not_done} runs not done: finish the sweep first "
                         "(or pass --allow-incomplete)")
    _refuse_invalid(src, statuses)
    attrs = st.attrs
    grid_name = str((attrs.get("grid") or {}).get("name") or "baseline")
    name = name or grid_name
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    target = baseline_path(name, directory)
    if target.resolve() == src:
        raise BlessError(f"{src} is already the baseline {name}")
    version, dirty = code_version()
    prov: Dict[str, Any] = {
        "name": name,
        "blessed_by": _user(),
        "blessed_at": now_iso(),
        "code_version": version,
        "code_dirty": bool(dirty),
        "store_code_version": attrs.get("code_version"),
        "store_code_dirty": attrs.get("code_dirty"),
        "source_store": str(src),
        "source_created": attrs.get("created"),
        "source_host": attrs.get("host"),
        "grid": grid_name,
        "message": message,
        "runs": {**counts, "not_done": not_done, "total": len(statuses)},
        "package_versions": attrs.get("package_versions"),
    }
    previous = read_provenance(name, directory)
    history = list((previous or {}).get("history", []))
    if previous:
        history.insert(0, {k: previous.get(k) for k in ("blessed_by", "blessed_at", "code_version",
                                                         "store_code_version", "source_store", "message")})
    tmp = directory / f".{name}.zarr.tmp-{os.getpid()}"
    old = directory / f".{name}.zarr.old-{os.getpid()}"
    for p in (tmp, old):
        if p.exists():
            shutil.rmtree(p)
    if compact:
        prov["dropped_variables"] = _compact_copy(src, tmp)
    else:
        shutil.copytree(src, tmp, ignore=shutil.ignore_patterns("*.lock", "__pycache__"))
    copy = Store.open(tmp, mode="r+")
    copy.group.attrs["baseline"] = {k: v for k, v in prov.items() if k != "package_versions"}
    consolidate(tmp)
    if target.exists():
        target.rename(old)
    tmp.rename(target)
    if old.exists():
        shutil.rmtree(old)
    _check_same(src, target, skip=prov.get("dropped_variables", ()))
    prov["history"] = history
    (directory / f"{name}.json").write_text(json.dumps(prov, indent=2, default=str) + "\n")
    out = dict(prov)
    out["path"] = str(target)
    out["bytes"] = tree_bytes(target)
    return out


def _refuse_invalid(src: Path, statuses: Any) -> None:
    """BlessError when an ok run holds impossible values (NaN where another seed is finite,
    inf, outside the physical bounds): a baseline with a bad seed would make every later
    comparison of that seed judge against it."""
    ds = open_store(src)
    ok = np.array([str(s) == rrec.STATUS_OK for s in statuses], dtype=bool)
    labels = [" ".join(t for t in str(lab).split() if not t.startswith("seed="))
              for lab in (ds["label"].values if "label" in ds else [""] * ds.sizes["run"])]
    bad = invalid_values(ds, ok, Tolerances.load(), groups=labels)
    if bad:
        i, name, _k, x, why, _nb, _ne = bad[0]
        runs = len({b[0] for b in bad})
        raise BlessError(f"{src}: {runs} ok runs hold impossible values (first: {name} = {x:g}, {why}, in run "
                         f"{str(ds['run'].values[i])}): not a baseline; rerun them")


#: Dimensions of the image variables a compact baseline leaves out (focal-plane images, 2-D PSDs).
IMAGE_DIMS = ("focal_x", "focal_y", "psd_kx", "psd_ky")


def _compact_copy(src: Path, dst: Path) -> List[str]:
    """Rewrite the store ``src`` at ``dst`` with one chunk per variable (same arrays, same
    attributes; the raw Zarr variables, before :func:`open_store` reshapes coordinates), without
    the image variables and their axes; returns their names."""
    with _quiet():
        raw = xr.open_zarr(str(src), consolidated=False, chunks=None, decode_cf=False)
        dropped = sorted(k for k, v in raw.variables.items() if any(d in v.dims for d in IMAGE_DIMS))
        raw = raw.drop_vars(dropped).load()
        enc = {k: ({"chunks": v.shape} if v.ndim else {}) for k, v in raw.variables.items()}
        raw.to_zarr(str(dst), mode="w-", zarr_format=3, consolidated=True, encoding=enc)
    return dropped


def _check_same(a: Path, b: Path, skip: Any = ()) -> None:
    """Raise BlessError unless the two stores read back identically (variables, dims, values),
    but for the variables ``skip`` that ``b`` leaves out."""
    da, db = open_store(a), open_store(b)
    da = da.drop_vars([k for k in skip if k in da.variables])
    if set(da.variables) != set(db.variables):
        raise BlessError(f"the baseline copy lost variables {sorted(set(da.variables) ^ set(db.variables))}")
    for k in da.variables:
        va, vb = np.asarray(da[k].values), np.asarray(db[k].values)
        if da[k].dims != db[k].dims or va.shape != vb.shape:
            raise BlessError(f"the baseline copy changed the shape of {k}")
        same = (np.array_equal(va, vb, equal_nan=True) if va.dtype.kind in "fc" else
                [str(x) for x in va.ravel()] == [str(x) for x in vb.ravel()])
        if not same:
            raise BlessError(f"the baseline copy changed the values of {k}")

"""``ristretto-grid sweep | status | show``: thin command-line front ends of the grid package."""
from __future__ import annotations

import argparse
import math
import signal
import sys
from typing import Any, Dict, List, Optional, Sequence
import logging
import warnings

import numpy as np
from tqdm import tqdm

from .lock import StoreLocked, describe, is_stale, read_lock
from .executor import ClusterStartError
from .expand import coord_name
from .paths import check_readable
from .store import DONE_STATUSES, SKELETON, Store, StoreUnreadable, _str_list, open_readable
from .sweeper import StoreWriteError, Sweep
from ..tolerances import Tolerances, invalid_values


# --------------------------------------------------------------------------- tables
def _num(v: Any, fmt: str) -> str:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    return "-" if not math.isfinite(f) else format(f, fmt)


def _axis_columns(ds: Any) -> List[str]:
    cols: List[str] = []
    for g in ds.attrs.get("grids") or [ds.attrs.get("grid") or {}]:
        for ax in (g or {}).get("axes", []):
            for k in ax:
                name = coord_name(k.lstrip("+~"))
                if name in ds.coords and name not in cols:
                    cols.append(name)
    for d in ds.attrs.get("cube_dims", []):
        if d in ds.coords and d not in cols:
            cols.append(d)
    return cols


def _values(ds: Any, name: str, n: int) -> np.ndarray:
    if name not in ds:
        return np.full(n, np.nan)
    v = np.asarray(ds[name].values, dtype=float)
    if v.ndim > 1:
        v = v.reshape(n, -1)
        ok = np.isfinite(v).any(axis=1)
        out = np.full(n, np.nan)
        out[ok] = np.nanmean(v[ok], axis=1)
        v = out
    return v


def _mean_se(a: np.ndarray) -> tuple:
    """(mean, standard error, n) of the finite values of ``a``: standard error = sample
    standard deviation (ddof=1) / sqrt(n), NaN for n < 2 (as analysis.tables.mean_se)."""
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return float("nan"), float("nan"), 0
    if a.size == 1:
        return float(a[0]), float("nan"), 1
    return float(a.mean()), float(a.std(ddof=1) / math.sqrt(a.size)), int(a.size)


def _pm(mean_text: str, se: float) -> str:
    """``mean_text`` (as printed) followed by ``± se`` written to the same last digit:
    ``2.030e-05 ± 0.012e-05`` (the mean's exponent), ``0.539 ± 0.001``, ``1.46 ± 0.01``."""
    if not math.isfinite(se) or mean_text == "-":
        return mean_text
    if "e" in mean_text:
        mant, exp = mean_text.split("e")
        dec = len(mant.split(".")[1]) if "." in mant else 0
        return f"{mean_text} ± {se / 10 ** int(exp):.{dec}f}e{exp}"
    dec = len(mean_text.split(".")[1]) if "." in mean_text else 0
    return f"{mean_text} ± {se:.{dec}f}"


def _invalid_runs(ds: Any, status: List[str], keys: List[tuple]) -> Dict[int, str]:
    """Ok runs holding values no run can have (NaN where another seed of the grid point ``keys[i]``
    is finite, inf, outside the physical bounds of conf/compare.yaml): run index -> what, for the
    first one."""
    ok = np.array([s == "ok" for s in status], dtype=bool)
    seeds = _str_list(ds["seed"].values) if "seed" in ds.coords else None

    def values(name: str) -> np.ndarray:
        try:
            return np.asarray(ds[name].values, dtype=float)
        except Exception:     # an unreadable variable: its damage is reported elsewhere, not here
            return np.full(ds[name].shape, np.nan)

    out: Dict[int, str] = {}
    for i, name, _k, x, why, _nb, _ne in invalid_values(ds, ok, Tolerances.load(), values=values, groups=keys):
        if i not in out:
            out[i] = f"{name}={_num(x, '.1e') if math.isfinite(x) else x} {why}" + (
                f" (seed={seeds[i]})" if seeds else "")
    return out


def results_table(ds: Any, max_reason: int = 60) -> str:
    """One line per grid point: mean rho_star, rho_planet, Strehl and relative integration
    time over the ok runs of that point (seeds averaged), failures marked.

    A point with >= 2 ok seeds prints each mean with its standard error (``mean ± s.e.``,
    sample standard deviation / sqrt(n), to the mean's last digit), and a footnote says so;
    a store of one seed per point prints the means alone, without footnote.  A point with an
    ok run holding impossible values (:func:`_invalid_runs`) is marked INVALID, never ok."""
    n = ds.sizes["run"]
    cols = _axis_columns(ds)
    group_cols = [c for c in cols if c != "seed"]
    colvals = [_str_list(ds[c].values) for c in group_cols]
    keys = [tuple(col[i] for col in colvals) for i in range(n)]
    status = _str_list(ds["status"].values)
    reason = _str_list(ds["reason"].values)
    rs, rp = _values(ds, "rho_star_mean", n), _values(ds, "rho_planet_mean", n)
    st = _values(ds, "strehl", n)
    tr = _values(ds, "relative_integration_time", n)
    invalid = _invalid_runs(ds, status, keys)
    order: Dict[tuple, List[int]] = {}
    for i, k in enumerate(keys):
        order.setdefault(k, []).append(i)
    header = group_cols + ["rho_star", "rho_planet", "strehl", "t_rel", "runs", "status"]
    rows = []
    n_se: List[int] = []          # ok seeds of the points printed with a standard error
    single = False                # a point with several runs but only one ok seed
    for k, idx in order.items():
        ok = [i for i in idx if status[i] == "ok"]
        vals = []
        for a, fmt in ((rs, ".3e"), (rp, ".3f"), (st, ".3f"), (tr, ".3g")):
            m, se, n_fin = _mean_se(a[ok]) if ok else (float("nan"), float("nan"), 0)
            vals.append(_pm(_num(m, fmt), se))
            if n_fin >= 2:
                n_se.append(n_fin)
        if len(ok) == 1 and len(idx) > 1:
            single = True
        bad = [i for i in idx if status[i] in ("failed", "diverged")]
        todo = [i for i in idx if status[i] not in ("ok", "failed", "diverged")]
        inv = [i for i in ok if i in invalid]
        if inv:
            mark = f"INVALID: {invalid[inv[0]]}" + (f" (+{len(inv) - 1} more)" if len(inv) > 1 else "")
        elif bad:
            first = bad[0]
            mark = f"{status[first].upper()}: {reason[first][:max_reason]}"
            if len(bad) > 1:
                mark += f" (+{len(bad) - 1} more)"
        elif todo:
            mark = "not done"
        else:
            mark = "ok"
        rows.append(list(k) + vals + [f"{len(ok)}/{len(idx)}", mark])
    text = _format(header, rows)
    if n_se:
        lo, hi = min(n_se), max(n_se)
        seeds = f"{lo}" if lo == hi else f"{lo}-{hi}"
        text += (f"\nmean ± standard error over {seeds} seeds (the ok runs of each point; "
                 "standard error = sample standard deviation / sqrt(n))")
        if single:
            text += "; a point with one ok seed: its value alone"
    if invalid:
        text += (f"\nINVALID: {len(invalid)} ok runs hold values no run can have (NaN where another seed is "
                 "finite, inf, or outside the physical bounds of conf/compare.yaml): their means are not results")
    return text


def _format(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(str(h)), *(len(str(r[j])) for r in rows)) if rows else len(str(h))
              for j, h in enumerate(header)]
    widths[-1] = len(header[-1])   # the last column is free text
    line = lambda r: "  ".join(str(v).ljust(w) for v, w in zip(r, widths)).rstrip()
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def _span(idx: Sequence[int]) -> str:
    """Run indices as ``a-b`` ranges: ``0-99, 200-299``."""
    out: List[List[int]] = []
    for i in idx:
        if out and out[-1][1] == i - 1:
            out[-1][1] = i
        else:
            out.append([i, i])
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in out)


def planned_names(attrs: Dict[str, Any]) -> List[str]:
    """The arrays written when the runs are planned (a resume writes them again from its plan)."""
    return list(attrs.get("run_coords", [])) + list(SKELETON)


def unreadable_lines(unreadable: Dict[str, List[int]], recovered: Optional[Dict[int, str]] = None,
                     planned: Sequence[str] = ()) -> List[str]:
    """One line per array with unreadable chunks: which runs, and what becomes of them."""
    lines = []
    for name, idx in sorted(unreadable.items()):
        if name == "status":
            kept = len([i for i in idx if i in (recovered or {})])
            fate = (f"{kept} done runs' statuses proven by their checksums, the rest not done; "
                    "the next sweep writes it again")
        elif name == "run":
            fate = "identities from the runs' configs; the next sweep writes it again"
        elif name in planned:
            fate = "planned values: the next sweep writes them again from its grid"
        else:
            fate = "their values read as missing; the next sweep recomputes the done ones"
        lines.append(f"damaged  {name}: unreadable chunk (checksum error or damaged file) of {len(idx)} runs "
                     f"(indices {_span(idx)}): {fate}")
    return lines


def verify_text(path: Any) -> tuple:
    """(text, number of damaged runs and unreadable arrays) of :meth:`Store.verify` on the
    store at ``path``: one line per array with unreadable chunks, one per damaged run."""
    st = Store.open(path, mode="r")
    check = st.verify()
    ids = st.run_ids
    labels = st.strings("label")
    lines = [f"verify   {check.checked} done runs checked: {len(check.damaged)} damaged"
             + (f", {check.unverified} without checksum (store format {st.format})" if check.unverified else "")]
    lines += unreadable_lines(check.unreadable, check.recovered, planned_names(st.attrs))
    if check.damaged:
        lines.append("damaged (recomputed by the next sweep on the store):")
        lines += [f"  {ids[i]}  {labels[i]}  {why}" for i, why in list(check.damaged.items())[:50]]
        if len(check.damaged) > 50:
            lines.append(f"  ... and {len(check.damaged) - 50} more")
    return "\n".join(lines), len(check.damaged) + len(check.unreadable)


def status_text(path: Any, damage: bool = True) -> str:
    """What ``status`` prints: counts, the sweep running, failed and not-done runs and
    (``damage``) one line per array with unreadable chunks."""
    st = Store.open(path, mode="r")
    ds, unreadable = open_readable(st, names=("status", "label", "reason"))
    status = _str_list(ds["status"].values)
    n = len(status)
    counts = {s: status.count(s) for s in ("ok", "diverged", "failed")}
    done = sum(counts.values())
    a = ds.attrs
    grids = a.get("grids") or [a.get("grid") or {}]
    lines = [
        f"store    {path}",
        f"grid     {', '.join(str(g.get('name')) for g in grids)} ({n} runs), created {a.get('created')} "
        f"on {a.get('host')}",
        f"code     {a.get('code_version')}{' (dirty)' if a.get('code_dirty') else ''}",
        f"runs     {done}/{n} done: {counts['ok']} ok, {counts['diverged']} diverged, {counts['failed']} failed; "
        f"{n - done} not done",
    ]
    info = read_lock(path)
    if info is None:
        lines.append("sweep    none running")
    elif is_stale(info):
        lines.append(f"sweep    none running (stale lock of a dead sweep: {describe(info)})")
    else:
        lines.append(f"sweep    running: {describe(info)}")
    recovered = {i: s for i, s in enumerate(status) if s in DONE_STATUSES}
    if damage:
        lines += unreadable_lines(unreadable, recovered, planned_names(a))
    labels = _str_list(ds["label"].values)
    reason = _str_list(ds["reason"].values)
    rid = _str_list(ds["run"].values)
    bad = [i for i in range(n) if status[i] in ("failed", "diverged")]
    if bad:
        lines.append("failed / diverged:")
        lines += [f"  {rid[i]}  {labels[i]}  {status[i]}: {reason[i][:200]}" for i in bad]
    todo = [i for i in range(n) if status[i] not in ("ok", "failed", "diverged")]
    if todo:
        lines.append("not done:")
        lines += [f"  {rid[i]}  {labels[i]}" for i in todo[:50]]
        if len(todo) > 50:
            lines.append(f"  ... and {len(todo) - 50} more")
    return "\n".join(lines)


def open_for_reading(path: Any, names: Any = None) -> tuple:
    """``(store, dataset, unreadable)`` of a results store for ``status``/``show``/``plot``:
    :func:`~.store.open_readable`.  A store that cannot be read at all (garbled metadata,
    unreadable run identities) raises :class:`StoreUnreadable`, one line naming the store."""
    p = check_readable(path)
    try:
        st = Store.open(p, mode="r")
        ds, unreadable = open_readable(st, names=names)
    except StoreUnreadable:
        raise
    except Exception as exc:
        raise StoreUnreadable(f"{p} cannot be read ({type(exc).__name__}: {exc}): a file of the store "
                              "it cannot be read without (metadata, run identities) is damaged") from exc
    return st, ds, unreadable


# --------------------------------------------------------------------------- commands
def plan_text(sw: Any) -> str:
    """What ``sweep --cfg`` prints: the store, the axes and every point with its identity."""
    plan = sw.plan
    lines = [f"grid     {plan.grid_name}: {len(plan.points)} runs ({plan.duplicates} duplicate points merged)",
             f"store    {sw.store_path}"]
    for ax in plan.axes:
        lines.append(f"axis     {', '.join(ax.keys)}: {', '.join('/'.join(st) for st in ax.steps)} ({ax.source})")
    if plan.fixed:
        lines.append(f"fixed    {' '.join(plan.fixed)}")
    c = plan.cluster_config
    lines.append(f"cluster  {c.kind} (n_workers {c.n_workers or 'one per core'}, isolation {c.isolation}, "
                 f"max_attempts {c.max_attempts}, run_timeout_s {c.run_timeout_s})")
    lines.append("points   run_id            instrument_id     label")
    lines += [f"         {p.run_id}  {p.instrument_id}  {p.label}" for p in plan.points]
    return "\n".join(lines)


def _interrupted_text(path: Any, ids: set) -> str:
    """One line after Ctrl-C: what the store holds of this sweep and how to resume."""
    try:
        st = Store.open(path, mode="r")
        done = [s for r, s in zip(st.run_ids, st.statuses()) if r in ids and s in DONE_STATUSES]
        held = f"{len(done)} of the {len(ids)} runs are stored in {path} ({done.count('ok')} ok)"
    except (OSError, ValueError, KeyError):
        held = f"nothing stored yet in {path}"
    return (f"ristretto-grid: interrupted: {held}; the runs in flight are lost; "
            "run the same command again to compute the rest")


def sweep_main(args: argparse.Namespace) -> int:
    progress = not getattr(args, "no_progress", False) and sys.stderr.isatty()
    sw = Sweep(list(args.overrides or []), extend=bool(getattr(args, "extend", False)),
               retry_failed=bool(getattr(args, "retry_failed", False)))
    if getattr(args, "cfg", False):
        print(plan_text(sw))
        return 0
    n = len(sw.plan.points)
    print(f"sweep {sw.plan.grid_name}: {n} runs -> {sw.store_path}", flush=True)
    if progress:
        log = lambda s: tqdm.write(s, file=sys.stderr)
    else:
        log = lambda s: print(s, file=sys.stderr, flush=True)

    def _term(signum: int, frame: Any) -> None:   # SIGTERM (e.g. a batch system) = Ctrl-C
        raise KeyboardInterrupt

    ids = {p.run_id for p in sw.plan.points}

    old = signal.signal(signal.SIGTERM, _term)
    try:
        res = sw.run(progress=progress, progress_lines=not progress, log=log)
    except StoreLocked as exc:
        print(f"ristretto-grid: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        _quiet_shutdown()
        print(_interrupted_text(sw.store_path, ids), file=sys.stderr)
        return 130
    except (ClusterStartError, StoreWriteError) as exc:   # no worker / the store cannot be written
        print(f"ristretto-grid: {exc}", file=sys.stderr)
        return 4
    finally:
        signal.signal(signal.SIGTERM, old)

    _, ds, _ = open_for_reading(res.store, names=_TABLE_VARS)
    print(results_table(ds))
    st = _str_list(ds["status"].values)
    mine = [s for r, s in zip(_str_list(ds["run"].values), st) if r in ids]
    retried = f", {res.retried_failed} failed runs recomputed" if res.retried_failed else ""
    print(f"{res.stored} runs stored in {res.wall_s:.1f} s ({res.already_done} already done, "
          f"{res.retries} retried{retried}); store {res.store}: {mine.count('ok')} ok, {mine.count('diverged')} diverged, "
          f"{mine.count('failed')} failed of {len(mine)}")
    if "failed" in mine and not res.retried_failed:
        print(f"{mine.count('failed')} failed runs are kept: `ristretto-grid sweep ... --retry-failed` "
              "(same overrides) recomputes them")
    return 1 if "failed" in mine else 0


def _quiet_shutdown() -> None:
    """After Ctrl-C: no log noise from Dask's own shutdown (tornado, distributed)."""
    for name in ("distributed", "tornado", "asyncio"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


def status_main(args: argparse.Namespace) -> int:
    """``status STORE [--verify]``: exit 0, or 1 when ``--verify`` finds damaged runs or
    unreadable chunks; 2 (one line) when the store cannot be read at all."""
    path = check_readable(args.store)
    try:
        text = status_text(path, damage=not getattr(args, "verify", False))
    except StoreUnreadable:
        raise
    except Exception as exc:   # a file outside the runs' chunks: say which, never a traceback
        raise StoreUnreadable(f"{path} cannot be read ({type(exc).__name__}: {exc}): a file of the store "
                              "it cannot be read without (metadata, run identities) is damaged") from exc
    damaged = 0
    if getattr(args, "verify", False):
        try:
            vtext, damaged = verify_text(path)
        except StoreUnreadable:
            raise
        except Exception as exc:
            raise StoreUnreadable(f"{path}: cannot be verified ({type(exc).__name__}: {exc})") from exc
        text += "\n" + vtext
    print(text)
    return 1 if damaged else 0


def _fourier_compare():
    try:
        # local: the Fourier model, a heavy import, loads only when its terms are asked for
        from ..fourier.compare import compare_with_fourier
    except ImportError:
        return None
    return compare_with_fourier


#: The variables :func:`results_table` reads (besides the axis coordinates).
_TABLE_VARS = ("status", "reason", "label", "rho_star_mean", "rho_planet_mean", "strehl",
               "relative_integration_time")


def damage_note(path: Any, unreadable: Dict[str, List[int]]) -> str:
    """The one line (stderr) of a command that read a store with unreadable chunks."""
    names = ", ".join(f"{n} ({len(i)} runs)" for n, i in sorted(unreadable.items()))
    return (f"ristretto-grid: {path} is damaged: unreadable chunks of {names} (runs whose values cannot "
            "be read are shown as not done); "
            f"`ristretto-grid status --verify {path}` lists the damaged runs and the next sweep on the "
            "store recomputes them")


def show_main(args: argparse.Namespace) -> int:
    """``show STORE``: the results table; runs in unreadable chunks are not done there, one
    line per damaged array follows the table, and the exit status is 1."""
    vs_fourier = getattr(args, "vs_fourier", False)      # the Fourier comparison reads every array
    _, ds, unreadable = open_for_reading(args.store, names=None if vs_fourier else _TABLE_VARS)
    table = results_table(ds)
    print(table)
    rc = 0
    if unreadable:
        status = _str_list(ds["status"].values)
        print("\n".join(unreadable_lines(unreadable, {i: s for i, s in enumerate(status) if s in DONE_STATUSES},
                                          planned_names(ds.attrs))))
        print(damage_note(args.store, unreadable), file=sys.stderr)
        rc = 1
    if vs_fourier:
        compare = _fourier_compare()
        if compare is None:
            print("--vs-fourier: the Fourier model is not available yet")
            return rc

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            cmp = compare(ds)
        cols = _axis_columns(ds)

        header = cols + ["rho_star e2e/fourier", "strehl e2e/fourier", "wfe e2e/fourier"]
        rows = []
        colvals = [_str_list(ds[c].values) for c in cols]
        for i in range(ds.sizes["run"]):
            def ratio(name: str) -> str:
                if name not in cmp:
                    return "-"
                v = np.asarray(cmp[name].values, dtype=float)[i]
                if np.ndim(v):
                    v = np.nanmean(v) if np.isfinite(v).any() else float("nan")
                return _num(v, ".3g")
            rows.append([col[i] for col in colvals] +
                        [ratio("rho_star_mean_ratio"), ratio("strehl_ratio"), ratio("wfe_nm_ratio")])
        print()
        print(_format(header, rows))
    return rc

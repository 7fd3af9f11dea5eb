"""``ristretto-grid plot | compare | bless``: thin command-line front ends of the analysis package.

Exit codes: 0 success (compare: no regression), 1 compare found a regression (plot: the store
has unreadable chunks, whose runs the figures leave out), 2 bad input (no such store, bad
tolerance file, bad selection, a store that cannot be blessed, a folder that cannot be written).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any
import json
import os
import shlex
import tempfile

import numpy as np

from ..config import ConfigError
from ..grid.paths import check_readable


def _err(msg: str) -> int:
    print(f"ristretto-grid: {msg}", file=sys.stderr)
    return 2


def add_parsers(sub: Any) -> None:
    """Add the subcommands plot, compare, bless, budget and study to the CLI's subparsers."""
    pl = sub.add_parser("plot", help="PNG figures of a results store")
    pl.add_argument("store", help="path of a results store (a .zarr folder)")
    pl.add_argument("--out", help="folder for the PNGs (default: <store>-figures beside the store)")
    pl.add_argument("--run", help="run id (or a unique prefix) of the per-run figures (default: first ok run)")
    pl.add_argument("--sel", action="append", metavar="KEY=VALUE",
                    help="choose the run of the per-run figures by its coordinates, e.g. --sel condition=p50 "
                         "--sel airmass=1.0 (repeatable)")
    pl.add_argument("--no-fourier", action="store_true", help="leave out the end-to-end vs Fourier figure")
    pl.add_argument("--dpi", type=int, default=110, help="resolution of the PNGs (dots per inch), default 110")
    pl.add_argument("--html", action="store_true",
                    help="also write figures.html: every figure and the store's provenance in one self-contained page")
    pl.set_defaults(func=plot_main)

    cp = sub.add_parser("compare", help="compare a store with a baseline; exit 1 on a regression")
    cp.add_argument("new", help="the store to check")
    cp.add_argument("baseline", help="the baseline store, or the name of one under results/baselines/")
    cp.add_argument("--tolerances", help="YAML merged over conf/compare.yaml (per-variable rel/abs)")
    cp.add_argument("--report", help="folder for report.md, changes.png and comparison.json")
    cp.add_argument("--html", action="store_true",
                    help="with --report: also report.html, the report and both stores' provenance in one self-contained page")
    cp.add_argument("--match", choices=("run_id", "label"), default="run_id",
                    help="match runs by identity (default) or by grid point (after a deliberate config change)")
    cp.add_argument("--exact", action="store_true",
                    help="any difference at all is a regression (determinism on one machine)")
    cp.set_defaults(func=compare_main)

    bl = sub.add_parser("bless", help="make a store the committed baseline (copy + provenance)")
    bl.add_argument("store", help="path of a finished results store")
    bl.add_argument("--name", help="baseline name (default: the store's grid name, e.g. nightly)")
    bl.add_argument("--dir", default=None, help="baselines folder (default results/baselines)")
    bl.add_argument("--message", "-m", default="", help="why this store becomes the baseline")
    bl.add_argument("--allow-incomplete", action="store_true", help="bless even with runs not done")
    bl.set_defaults(func=bless_main)

    bu = sub.add_parser("budget", help="error budget of one configuration: its ablation set as a small sweep")
    bu.add_argument("overrides", nargs="*", help="Hydra overrides of the configuration (and store=, cluster.*, "
                    "seed=1,2,3 for the seeds)")
    bu.add_argument("--out", help="folder for budget.md, budget.png, budget.json (default <store>-budget)")
    bu.add_argument("--no-fourier", action="store_true", help="leave out the Fourier model's terms")
    bu.add_argument("--no-progress", action="store_true", help="no progress bar (progress lines when stderr is not a terminal)")
    bu.set_defaults(func=budget_main)

    sd = sub.add_parser("study", help="the study: paper60 x (full, no chromatic shift, no noise) x seeds, "
                        "then its figures and a Markdown report")
    sd.add_argument("overrides", nargs="*", help="Hydra overrides (seed=1,2,3 for the seeds, fidelity=paper, "
                    "store=, cluster.*); grid=study unless given")
    sd.add_argument("--report-only", metavar="STORE", help="no sweep: write the report of this study store")
    sd.add_argument("--out", help="report folder (default <store>-report)")
    sd.add_argument("--no-fourier", action="store_true", help="leave out the Fourier model's columns and figures")
    sd.add_argument("--html", action="store_true",
                    help="also write report.html: the report, its figures and the store's provenance in one page")
    sd.add_argument("--no-progress", action="store_true", help="no progress bar (progress lines when stderr is not a terminal)")
    sd.set_defaults(func=study_main)


def _unwritable(folder: Path) -> str:
    """Why figures cannot be written into ``folder`` (created if missing), or ""."""
    anc = folder
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        return f"{anc} is a file, not a folder"
    try:
        fd, name = tempfile.mkstemp(prefix=".ristretto-probe-", dir=str(anc))
        os.close(fd)
        os.unlink(name)
    except OSError as exc:
        return exc.strerror or str(exc)
    return ""


def plot_main(args: argparse.Namespace) -> int:
    """``plot STORE``: the figures of a store.  Runs in unreadable chunks are left out (one
    line per damaged array, exit 1); a folder that cannot be written is one line, exit 2."""
    from ..grid.commands import damage_note, planned_names, unreadable_lines  # local: keeps the CLI start fast
    from ..grid.store import DONE_STATUSES, Store, open_readable  # local: keeps the CLI start fast
    from .figures import make_figures  # local: keeps the CLI start fast
    from .tables import parse_sel  # local: keeps the CLI start fast

    store = Path(args.store)
    if args.dpi < 10:
        return _err(f"--dpi {args.dpi}: must be >= 10")
    try:
        ds, unreadable = open_readable(Store.open(check_readable(store), mode="r"))
    except (ConfigError, FileNotFoundError) as exc:
        return _err(str(exc))
    except Exception as exc:     # metadata or run identities unreadable: the store cannot be read
        return _err(f"{store} cannot be read ({type(exc).__name__}: {exc}): a file of the store it cannot be "
                    "read without (metadata, run identities) is damaged")
    out = Path(args.out) if args.out else store.with_name(store.name.removesuffix(".zarr") + "-figures")
    why = _unwritable(out)
    if why:
        return _err(f"cannot write the figures to {out}: {why}; pass --out DIR (a folder that can be written)")
    try:
        sel = parse_sel(args.sel)
        written = make_figures(ds, out, run=args.run, sel=sel, fourier=not args.no_fourier, dpi=args.dpi)
    except ValueError as exc:
        return _err(str(exc))
    except OSError as exc:
        return _err(f"cannot write the figures to {out}: {exc.strerror or exc}; pass --out DIR "
                    "(a folder that can be written)")
    for name, where in written.items():
        print(f"{name:22s} {where}")
    if args.html:
        from .html import figures_page  # local: keeps the CLI start fast

        made = {n: w for n, w in written.items() if not str(w).startswith("skipped")}
        skipped = [f"{n}: {str(w).removeprefix('skipped: ')}" for n, w in written.items() if n not in made]
        page = out / "figures.html"
        page.write_text(figures_page(made, dict(ds.attrs), f"Figures of {store.name}",
                                     intro=f"`ristretto-grid plot {store}`: {ds.sizes['run']} runs.", skipped=skipped))
        print(f"{'figures.html':22s} {page}")
    if unreadable:
        status = [str(s) for s in np.asarray(ds["status"].values).reshape(-1)]
        recovered = {i: s for i, s in enumerate(status) if s in DONE_STATUSES}
        print("\n".join(unreadable_lines(unreadable, recovered, planned_names(ds.attrs))))
        print(damage_note(store, unreadable), file=sys.stderr)
        return 1
    return 0


def compare_main(args: argparse.Namespace) -> int:
    from .baseline import resolve_baseline  # local: keeps the CLI start fast
    from .compare import Tolerances, compare_stores, write_report  # local: keeps the CLI start fast

    if args.html and not args.report:
        return _err("--html needs --report DIR")
    base = resolve_baseline(args.baseline)
    try:
        for p in (Path(args.new), base):
            check_readable(p)
    except ConfigError as exc:
        return _err(str(exc))
    try:
        tol = Tolerances.load(args.tolerances)
        cmp = compare_stores(args.new, base, tol, match=args.match, exact=args.exact)
    except (ConfigError, ValueError) as exc:
        return _err(str(exc))
    print(cmp.summary())
    if args.report:
        path = write_report(cmp, args.report)
        print(f"report {path}")
        if args.html:
            from ..grid.store import open_store  # local: keeps the CLI start fast
            from .html import write_report_html  # local: keeps the CLI start fast

            stores = [(f"new: {args.new}", dict(open_store(args.new).attrs)),
                      (f"baseline: {base}", dict(open_store(base).attrs))]
            print(f"report {write_report_html(Path(path), stores=stores)}")
    return 1 if cmp.regressed else 0


def bless_main(args: argparse.Namespace) -> int:
    from .baseline import BASELINES_DIR, SIZE_LIMIT_BYTES, BlessError, bless  # local: keeps the CLI start fast

    try:
        check_readable(args.store)
        prov = bless(args.store, name=args.name, directory=args.dir or BASELINES_DIR, message=args.message,
                     allow_incomplete=args.allow_incomplete)
    except (BlessError, ConfigError, FileNotFoundError, ValueError) as exc:
        return _err(str(exc))
    r = prov["runs"]
    print(f"blessed {prov['source_store']} as {prov['path']} ({r['ok']} ok, {r['diverged']} diverged, "
          f"{r['failed']} failed; {prov['bytes'] / 1024:.0f} KiB)")
    print(f"by {prov['blessed_by']} at {prov['blessed_at']}, code {prov['code_version']}"
          f" (store computed by {prov['store_code_version']})")
    if prov["bytes"] > SIZE_LIMIT_BYTES:
        print(f"warning: the baseline is {prov['bytes'] / 2**20:.1f} MiB, above the "
              f"{SIZE_LIMIT_BYTES / 2**20:.0f} MiB a committed baseline should stay under", file=sys.stderr)
    print(f"commit {prov['path']} and {Path(prov['path']).with_suffix('.json')}")
    return 0


def budget_main(args: argparse.Namespace) -> int:
    """``ristretto-grid budget [overrides]``: run the ablation set of one configuration
    (conf/grid/budget.yaml) on the cluster, then print and plot its error budget."""
    from ..grid.sweeper import Sweep  # local: keeps the CLI start fast
    from ..grid.store import open_store  # local: keeps the CLI start fast
    from . import budget as B  # local: keeps the CLI start fast

    overrides = [o for o in (args.overrides or []) if not o.startswith("grid=")]
    sw = Sweep(["grid=budget", *overrides], extend=True)        # every point composed and validated
    full = next(p for p in sw.plan.points if B.variant_names_of_config(p.config) == "full")
    print(f"budget: {len(sw.plan.points)} runs (10 variants x seeds) -> {sw.store_path}", flush=True)
    res = sw.run(progress=not args.no_progress and sys.stderr.isatty(),
                 log=lambda s: print(s, file=sys.stderr, flush=True))
    ds = open_store(res.store)
    ids = {p.run_id for p in sw.plan.points}
    keep = [i for i, r in enumerate(np.asarray(ds["run"].values).tolist()) if str(r) in ids]
    b = B.budget(ds.isel(run=keep))
    if not args.no_fourier:
        b.fourier = B.fourier_terms(full.config, n_modes=int(ds.sizes.get("mode", 0)))
    text = B.budget_text(b)
    print(text)
    out = Path(args.out) if args.out else Path(str(res.store).rstrip("/") + "-budget")
    out.mkdir(parents=True, exist_ok=True)
    (out / "budget.md").write_text(text + "\n")
    fig = B.budget_figure(b)
    fig.savefig(out / "budget.png", dpi=120)
    summary = {t: {m: [float(x) for x in np.atleast_1d(s.mean)] for m, s in d.items()} for t, d in b.terms.items()}
    (out / "budget.json").write_text(json.dumps({"seeds": b.seeds, "terms": summary,
                                                 "missing": b.missing}, indent=1))
    print(f"budget written to {out}/ (budget.md, budget.png, budget.json)")
    return 0 if not b.missing else 1


def study_main(args: argparse.Namespace) -> int:
    """``ristretto-grid study [overrides]``: sweep the study grid (conf/grid/study.yaml) on the
    cluster, then write its figures and report.md (:mod:`ristretto_grid.analysis.study`).
    Exit 0; 1 when a run failed (it is in the report's failures); 2 bad input."""
    from ..grid.store import open_store  # local: keeps the CLI start fast
    from . import study as S  # local: keeps the CLI start fast

    log = lambda s: print(s, file=sys.stderr, flush=True)   # noqa: E731
    command = "ristretto-grid study " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if sys.argv[1:2] == ["study"] else ""
    if args.report_only:
        if args.overrides:
            return _err("study --report-only STORE takes no overrides")
        path = check_readable(args.report_only)
        ds = open_store(path)
        failed = 0
    else:
        from ..grid.sweeper import Sweep  # local: keeps the CLI start fast

        ov = list(args.overrides or [])
        if not any(o.startswith("grid=") for o in ov):
            ov.insert(0, "grid=study")
        sw = Sweep(ov, extend=True)
        print(f"study: {len(sw.plan.points)} runs -> {sw.store_path}", flush=True)
        res = sw.run(progress=not args.no_progress and sys.stderr.isatty(), log=log)
        path = res.store
        ds = open_store(path)
        ids = {p.run_id for p in sw.plan.points}
        keep = [i for i, r in enumerate(np.asarray(ds["run"].values).tolist()) if str(r) in ids]
        ds = ds.isel(run=keep)
        failed = res.counts.get("failed", 0)
    if not any(v == "full" for v in S.study_variants(ds)):
        return _err(f"{path}: no run of the full model (is it a study store? conf/grid/study.yaml)")
    out = Path(args.out) if args.out else Path(str(path).rstrip("/") + "-report")
    S.study_report(ds, out, command=command, fourier=not args.no_fourier, log=log, store_path=str(path))
    print(f"study report written to {out}/report.md ({len(list((out / 'figures').glob('*.png')))} figures)")
    if args.html:
        from .html import write_report_html  # local: keeps the CLI start fast

        print(f"study report page: {write_report_html(out / 'report.md', dict(ds.attrs))}")
    return 1 if failed else 0

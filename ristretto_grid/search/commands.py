"""``ristretto-grid search``: the thin command-line front end of :mod:`ristretto_grid.search`.

Exit codes: 0 done, 2 bad input (a bad search space, names the key), 3 the search (or its
store) is being written by another live process, 4 no cluster / the store cannot be written,
130 interrupted (the same command resumes).
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path
from typing import Any

from ..config import ConfigError


def add_parser(sub: Any) -> None:
    s = sub.add_parser("search", help="Optuna design search: Fourier screening, then end-to-end stages into a store")
    s.add_argument("overrides", nargs="*",
                   help="search=NAME (conf/search/NAME.yaml), then: KEY=interval(a,b)|choice(..)|range(..) adds or "
                        "replaces a design axis, KEY=VALUE pins a key for every trial, search.SETTING=VALUE "
                        "(e.g. search.stage1.trials=50), store=PATH, cluster.KEY=VALUE")
    s.add_argument("--stages", default="1,2,3", help="the stages to run, e.g. 1 or 2,3 (default 1,2,3)")
    s.add_argument("--report-only", action="store_true", help="only (re)draw the report from the study")
    s.add_argument("--report", help="folder of the report (default <store>-report beside the store)")
    s.add_argument("--cfg", action="store_true", help="print the search (axes, settings, store) and exit")
    s.set_defaults(func=search_main)


def _stages(text: str) -> list:
    try:
        out = sorted({int(x) for x in text.split(",") if x.strip()})
    except ValueError:
        raise ConfigError(f"--stages {text}: a comma-separated list of 1, 2, 3") from None
    if not out or any(s not in (1, 2, 3) for s in out):
        raise ConfigError(f"--stages {text}: a comma-separated list of 1, 2, 3")
    return out


def search_main(args: argparse.Namespace) -> int:
    # local: Dask, Optuna and Hydra load only when this command runs (the CLI starts fast)
    from ..grid.cluster import ClusterStartError  # local: as above
    from ..grid.lock import StoreLocked  # local: as above
    from ..grid.sweeper import StoreWriteError  # local: as above
    from .report import write_report  # local: as above
    from .study import Search  # local: as above

    stages = _stages(args.stages)
    se = Search(list(args.overrides or []))
    report_dir = Path(args.report) if args.report else se.store_path.with_name(se.store_path.stem + "-report")
    if args.cfg:
        print(json.dumps({"search": se.spec.name, "store": str(se.store_path), "study": str(se.journal),
                          "params": {p.key: p.text for p in se.spec.params}, "fixed": se.spec.fixed,
                          "settings": se.spec.settings}, indent=1, default=str))
        return 0
    if args.report_only:
        if not se.journal.is_file():
            raise ConfigError(f"--report-only: no study {se.journal} (run the search first, or give its store=PATH)")
        s = write_report(se.spec, se.journal, report_dir)
        print(f"report {report_dir / 'report.md'} ({', '.join(Path(f).name for f in s['figures'])})")
        return 0
    log = lambda m: print(m, file=sys.stderr, flush=True)
    print(f"search {se.spec.name}: {len(se.spec.params)} axes, stages {','.join(map(str, stages))}; "
          f"study {se.journal}, store {se.store_path}", flush=True)

    def _term(signum: int, frame: Any) -> None:   # SIGTERM (a batch system) = Ctrl-C
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, _term)
    try:
        results = se.run(stages=stages, log=log)
    except StoreLocked as exc:
        print(f"ristretto-grid: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print(f"ristretto-grid: interrupted; the same command resumes the search ({se.journal})", file=sys.stderr)
        return 130
    except (ClusterStartError, StoreWriteError) as exc:
        print(f"ristretto-grid: {exc}", file=sys.stderr)
        return 4
    finally:
        signal.signal(signal.SIGTERM, old)
    for r in results:
        sp = f", Spearman vs stage {r.stage - 1} {r.spearman:.2f} (n={r.spearman_n})" if r.spearman is not None else ""
        print(f"stage {r.stage}: {r.trials} trials in the study, {r.computed} computed now, {r.reused} reused, "
              f"{r.wall_s:.0f} s{sp}")
    s = write_report(se.spec, se.journal, report_dir)
    print(f"report {report_dir / 'report.md'}")
    for c, e in s["best_per_condition"].items():
        se_ = e.get("rho_star_mean_se")
        pm = f" ± {se_:.1e}" if se_ is not None else ""
        print(f"best at {c} (stage {e['stage']}, trial {e['trial']}): rho_star {e['rho_star_mean']:.3e}{pm}  "
              + " ".join(f"{k}={v}" for k, v in e["params"].items()))
    return 0

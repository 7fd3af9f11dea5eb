"""The ``ristretto-grid`` command line: thin, it parses, calls the library and prints.

    ristretto-grid simulate [overrides] [--out FILE] [--json]
    ristretto-grid bench    [overrides] [--json] [--frames N]
    ristretto-grid sweep    [overrides] [--extend] [--no-progress]
    ristretto-grid status   STORE
    ristretto-grid show     STORE [--vs-fourier]
    ristretto-grid fourier  [overrides]
    ristretto-grid plot     STORE [--out DIR] [--run RUN | --sel KEY=VALUE ...] [--no-fourier]
    ristretto-grid compare  NEW BASELINE [--tolerances FILE] [--report DIR] [--match run_id|label] [--exact]
    ristretto-grid bless    STORE [--name NAME] [--message TEXT]

Overrides are Hydra overrides (``condition=p90 airmass=2.0 xao=baseline``). Configuration
errors exit with status 2 and a message naming the key.
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Callable, List, Optional

from .config import ConfigError


def _cmd_simulate(args: argparse.Namespace) -> int:
    from .config import compose
    from .simulate import simulate, summary_text

    cfg = compose(args.overrides)
    ds = simulate(cfg, progress=not args.no_progress)
    if args.json:
        from .simulate import summary_dict

        print(json.dumps(summary_dict(ds), indent=2))
    else:
        print(summary_text(ds))
    if args.out:
        from .simulate import save_record

        path = save_record(ds, args.out)
        print(f"saved {path}")
    return 0 if str(ds["status"].values) == "ok" else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_bench, format_bench

    result = run_bench(args.overrides, n_frames=args.frames)
    print(json.dumps(result) if args.json else format_bench(result))
    return 0


def _grid_command(name: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        from .grid import commands

        return getattr(commands, name)(args)

    return run


def _cmd_fourier(args: argparse.Namespace) -> int:
    from .fourier import commands

    return commands.fourier_main(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ristretto-grid", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="run one configuration and print its summary")
    s.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. condition=p90 airmass=2.0")
    s.add_argument("--out", help="save the record (.zarr or .nc by suffix)")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_simulate)

    b = sub.add_parser("bench", help="milliseconds per closed-loop frame and its breakdown")
    b.add_argument("overrides", nargs="*")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.add_argument("--frames", type=int, default=200, help="frames to time (after warm-up)")
    b.set_defaults(func=_cmd_bench)

    w = sub.add_parser("sweep", help="run a grid of configurations into a Zarr store")
    w.add_argument("overrides", nargs="*", help="Hydra overrides; key=a,b adds a sweep axis")
    w.add_argument("--extend", action="store_true", help="allow adding runs of a different grid to an existing store")
    w.add_argument("--no-progress", action="store_true")
    w.set_defaults(func=_grid_command("sweep_main"))

    st = sub.add_parser("status", help="done / failed / missing runs of a store")
    st.add_argument("store")
    st.add_argument("--verify", action="store_true",
                    help="recompute every done run's checksum and list the damaged runs (exit 1 if any)")
    st.set_defaults(func=_grid_command("status_main"))

    sh = sub.add_parser("show", help="table of mean rho_star, rho_planet, Strehl per grid point")
    sh.add_argument("store")
    sh.add_argument("--vs-fourier", action="store_true", help="compare with the Fourier model at the same points")
    sh.set_defaults(func=_grid_command("show_main"))

    f = sub.add_parser("fourier", help="analytic (PSD) model of one configuration")
    f.add_argument("overrides", nargs="*")
    f.add_argument("--json", action="store_true")
    f.set_defaults(func=_cmd_fourier)

    from .analysis.commands import add_parsers as _analysis_parsers   # plot, compare, bless

    _analysis_parsers(sub)
    return p


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"ristretto-grid: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ristretto-grid: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""The ``ristretto-grid`` command line: thin, it parses, calls the library and prints.

    ristretto-grid simulate [overrides] [--out FILE] [--json] [--cfg]
    ristretto-grid bench    [overrides] [--json] [--frames N] [--run] [--cfg]
    ristretto-grid sweep    [overrides] [--extend] [--retry-failed] [--no-progress] [--cfg]
    ristretto-grid status   STORE
    ristretto-grid show     STORE [--vs-fourier]
    ristretto-grid fourier  [overrides] [--json] [--cfg]
    ristretto-grid plot     STORE [--out DIR] [--run RUN | --sel KEY=VALUE ...] [--no-fourier]
    ristretto-grid compare  NEW BASELINE [--tolerances FILE] [--report DIR] [--match run_id|label] [--exact]
    ristretto-grid bless    STORE [--name NAME] [--message TEXT]
    ristretto-grid search   search=NAME [overrides] [--stages 1,2,3] [--report-only] [--cfg]

Overrides are Hydra overrides (``condition=p90 airmass=2.0 xao=baseline``). Configuration
errors, bad paths and bad arguments are checked before any work and exit with status 2 and
one line naming the key or the path; ``--cfg`` prints the resolved config and the run
identity without running.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Callable, List, Optional
import os
import shutil
import tempfile
import threading
import time
from importlib import metadata

import yaml

from .config import ConfigError, compose, instrument_id, run_id, running_model, to_plain
from .analysis.commands import add_parsers as _analysis_parsers
from .search.commands import add_parser as _search_parser
from .grid.paths import _why
from .grid.provenance import code_version

#: Suffixes ``simulate --out`` can write.
RECORD_SUFFIXES = (".zarr", ".nc", ".netcdf")


def version_text() -> str:
    """``ristretto-grid VERSION (code CODE_VERSION)``."""
    try:
        pkg = metadata.version("ristretto-grid")
    except metadata.PackageNotFoundError:   # running from a checkout that is not installed
        pkg = "(not installed)"
    code, _ = code_version()
    return f"ristretto-grid {pkg} (code {code})"


def config_text(cfg) -> str:
    """The resolved config (YAML) and its identities: what ``--cfg`` prints."""
    plain = to_plain(cfg)
    return (yaml.safe_dump(plain, sort_keys=False).rstrip() +
            f"\n# run_id {run_id(plain)}  instrument_id {instrument_id(plain)}")


def is_zarr_store(p: Path) -> bool:
    """A directory holding Zarr metadata (v3 ``zarr.json``, v2 ``.zgroup`` / ``.zarray``): a results store."""
    return p.is_dir() and any((p / m).exists() for m in ("zarr.json", ".zgroup", ".zarray"))


def check_out_path(out: Optional[str], force: bool = False) -> None:
    """ConfigError (exit 2) for an ``--out`` the record could not be saved to, before running.

    Refused: a suffix other than .zarr / .nc; a parent folder that does not exist or in which
    nothing can be created (tried with a probe: ``os.access`` says yes to root even on /proc);
    any existing directory (a Zarr store is someone's results, a plain folder would lose its
    contents: never overwritten, even with ``force``); an existing file unless ``force``."""
    if not out:
        return
    p = Path(out)
    if p.suffix not in RECORD_SUFFIXES:
        raise ConfigError(f"--out {out}: use a .zarr or .nc suffix (the format is chosen by it)")
    if p.is_dir():
        what = "a results store (Zarr)" if is_zarr_store(p) else "an existing folder"
        raise ConfigError(f"--out {out}: is {what}; simulate never overwrites a folder, even with --force: "
                          "choose another path or remove it")
    if p.exists() or p.is_symlink():
        if not force:
            raise ConfigError(f"--out {out}: the file exists; --force overwrites it")
        if not os.access(p, os.W_OK) and not p.is_symlink():
            raise ConfigError(f"--out {out}: the file exists and cannot be overwritten")
    parent = p.absolute().parent
    if not parent.is_dir():
        raise ConfigError(f"--out {out}: the folder {parent} does not exist")
    try:
        probe = tempfile.mkdtemp(dir=parent, prefix=f".{p.name}.probe-")
        os.rmdir(probe)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot write in {parent} ({_why(exc)})") from None


def save_out(ds: Any, out: str, force: bool) -> Path:
    """Save the record at ``out`` (:func:`ristretto_grid.simulate.save_record`): the path is checked
    again (something may have appeared there during the run), the record written under a hidden
    name beside it and renamed into place: a failed save leaves no half record at ``out`` (and a
    .nc file that ``--force`` replaces stays as it was)."""
    from .simulate import save_record  # local: keeps the CLI start fast

    check_out_path(out, force)
    p = Path(out)
    tmp = p.with_name(f".{p.stem}.tmp-{os.getpid()}{p.suffix}")
    try:
        save_record(ds, str(tmp))
        if p.is_dir():                          # appeared since the check: never replaced
            raise FileExistsError(f"{out} appeared during the run")
        if tmp.is_dir() and (p.exists() or p.is_symlink()):
            p.unlink()                          # a file, overwritten with --force
        os.replace(tmp, p)
    except (OSError, ValueError) as exc:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp.exists():
            tmp.unlink()
        raise ConfigError(f"--out {out}: the record could not be saved ({type(exc).__name__}: {exc})") from None
    return p


class BatchProgress:
    """Progress of ``simulate`` for a log (stderr not a TTY): a line every ``every_s`` seconds,
    "calibrating" until the first frame (minutes at paper fidelity from an empty cache), then
    the frames done and the ETA. A callable ``(done, total)`` for :func:`simulate`."""

    def __init__(self, every_s: float = 30.0, write: Optional[Callable[[str], None]] = None) -> None:
        self._time = time.monotonic
        self.every_s = every_s
        self.write = write or (lambda s: print(s, file=sys.stderr, flush=True))
        self.t0 = self.last = self._time()
        self.done, self.total = 0, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True, name="simulate-progress")

    def __enter__(self) -> "BatchProgress":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)

    def __call__(self, done: int, total: int) -> None:
        self.done, self.total = done, total

    def line(self) -> str:
        el = self._time() - self.t0
        if not self.done:
            return f"simulate: building the instrument (calibration, cached), {el:.0f} s elapsed"
        eta = el / self.done * (self.total - self.done)
        return (f"simulate: frame {self.done}/{self.total} ({100 * self.done / max(self.total, 1):.0f} %), "
                f"{el:.0f} s elapsed, ETA {eta:.0f} s")

    def _beat(self) -> None:
        while not self._stop.wait(min(5.0, self.every_s)):
            if self._time() - self.last >= self.every_s:
                self.last = self._time()
                self.write(self.line())


def _cmd_simulate(args: argparse.Namespace) -> int:
    from .simulate import simulate, summary_dict, summary_text  # local: keeps the CLI start fast

    check_out_path(args.out, args.force)
    cfg = compose(args.overrides)
    if args.cfg:
        print(config_text(cfg))
        return 0
    if args.no_progress:
        ds = simulate(cfg, progress=None)
    elif sys.stderr.isatty():
        ds = simulate(cfg, progress=True)
    else:   # a batch log: a line every 30 s (calibration first, then frames), no bar
        with BatchProgress() as bp:
            ds = simulate(cfg, progress=bp)
    if args.json:
        print(json.dumps(summary_dict(ds), indent=2))
    else:
        print(summary_text(ds))
    if args.out:
        path = save_out(ds, args.out, args.force)
        print(f"saved {path}")
    return 0 if str(ds["status"].values) == "ok" else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    # local: keeps the CLI start fast
    from .bench import format_bench, format_run_bench, run_bench, run_simulate_bench

    if args.frames < 1:
        raise ConfigError(f"--frames {args.frames}: must be >= 1")
    if args.cfg:
        print(config_text(compose(args.overrides)))
        return 0
    if args.run:
        result = run_simulate_bench(args.overrides)
        print(json.dumps(result) if args.json else format_run_bench(result))
        return 0
    result = run_bench(args.overrides, n_frames=args.frames)
    print(json.dumps(result) if args.json else format_bench(result))
    return 0


def _grid_command(name: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        from .grid import commands  # local: keeps the CLI start fast

        return getattr(commands, name)(args)

    return run


def _cmd_fourier(args: argparse.Namespace) -> int:
    from .fourier import commands  # local: keeps the CLI start fast

    with running_model("fourier"):   # the memory check estimates the model this command runs
        if args.cfg:
            print(config_text(compose(args.overrides)))
            return 0
        return commands.fourier_main(args)


OVERRIDES_HELP = ("Hydra overrides, e.g. condition=p90 airmass=2.0 xao=baseline (names of conf/; "
                  "a misspelled key fails with the closest one)")
CFG_HELP = "print the resolved config (YAML) and its run identity, and exit without running"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ristretto-grid", description=__doc__.split("\n\n")[0])
    p.add_argument("--version", action="version", version="%(prog)s", help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("simulate", help="run one configuration and print its summary")
    s.add_argument("overrides", nargs="*", help=OVERRIDES_HELP)
    s.add_argument("--out", help="save the record to this file (.zarr or .nc, by suffix; checked before the run; "
                                 "an existing file is refused unless --force, a folder or results store always)")
    s.add_argument("--force", action="store_true", help="--out may overwrite an existing file (never a folder or store)")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--cfg", action="store_true", help=CFG_HELP)
    s.set_defaults(func=_cmd_simulate)

    b = sub.add_parser("bench", help="milliseconds per closed-loop frame and its breakdown")
    b.add_argument("overrides", nargs="*", help=OVERRIDES_HELP)
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.add_argument("--frames", type=int, default=200, help="frames to time at least (from steady state)")
    b.add_argument("--run", action="store_true",
                   help="time a whole simulate of the default duration and split it (bootstrap, probes, ...)")
    b.add_argument("--cfg", action="store_true", help=CFG_HELP)
    b.set_defaults(func=_cmd_bench)

    w = sub.add_parser("sweep", help="run a grid of configurations into a Zarr store")
    w.add_argument("overrides", nargs="*", help="Hydra overrides: grid=NAME, store=PATH, cluster.KEY=VALUE; "
                                                "key=a,b adds a sweep axis, key=value pins one")
    w.add_argument("--extend", action="store_true", help="allow adding runs of a different grid to an existing store")
    w.add_argument("--retry-failed", action="store_true",
                   help="recompute the runs stored failed (e.g. timed out, or after a fix); diverged runs are kept")
    w.add_argument("--no-progress", action="store_true",
                   help="no progress bar (a line per finished run is printed instead)")
    w.add_argument("--cfg", action="store_true",
                   help="print the plan (store, points with their run identity) and exit without running")
    w.set_defaults(func=_grid_command("sweep_main"))

    st = sub.add_parser("status", help="done / failed / missing runs of a store")
    st.add_argument("store", help="path of a results store (a .zarr folder)")
    st.add_argument("--verify", action="store_true",
                    help="recompute every done run's checksum and list the damaged runs (exit 1 if any)")
    st.set_defaults(func=_grid_command("status_main"))

    sh = sub.add_parser("show", help="table of mean rho_star, rho_planet, Strehl per grid point")
    sh.add_argument("store", help="path of a results store (a .zarr folder)")
    sh.add_argument("--vs-fourier", action="store_true", help="compare with the Fourier model at the same points")
    sh.set_defaults(func=_grid_command("show_main"))

    f = sub.add_parser("fourier", help="analytic (PSD) model of one configuration")
    f.add_argument("overrides", nargs="*", help=OVERRIDES_HELP)
    f.add_argument("--json", action="store_true", help="print one JSON object")
    f.add_argument("--cfg", action="store_true", help=CFG_HELP)
    f.set_defaults(func=_cmd_fourier)

    _analysis_parsers(sub)
    _search_parser(sub)
    return p


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    if argv is None:
        argv = sys.argv[1:]
    if list(argv)[:1] == ["--version"]:
        print(version_text())
        return 0
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"ristretto-grid: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ristretto-grid: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader of our output went away (``status STORE | head``): not an error
        _silence_stdout()
        return 0


def _silence_stdout() -> None:
    """After a broken pipe: point stdout at /dev/null so that the exit flush does not fail."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):   # stdout is not a real file (captured in tests)
        return


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

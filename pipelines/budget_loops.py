#!/usr/bin/env python3
"""Error budget of one seeing / airmass for the 4 loop settings of paper60, e2e beside Fourier:
the ablation set of each loop setting (``ristretto-grid budget``) into one
store, then one Markdown table of every term per loop setting and the per-KL-mode-bin ratio
e2e / Fourier.

    python3 pipelines/budget_loops.py [--out DIR] [overrides ...]
    e.g. python3 pipelines/budget_loops.py condition=p50 airmass=1.25 store=results/budget-p50.zarr

Defaults: condition=p50 airmass=1.25, 3 seeds (conf/grid/budget.yaml), quick fidelity; runs
already in the store are not recomputed. Writes DIR/budget_loops.md (default <store>-loops/)
and each loop setting's budget.md / budget.png under DIR/<loop>/.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

LOOPS = (("2 kHz, delay 1, gain 1", ["xao.rate_hz=2000.0", "xao.delay_frames=1", "xao.gain=1.0"]),
         ("2 kHz, delay 2, gain 0.4", ["xao.rate_hz=2000.0", "xao.delay_frames=2", "xao.gain=0.4"]),
         ("4 kHz, delay 1, gain 1", ["xao.rate_hz=4000.0", "xao.delay_frames=1", "xao.gain=1.0"]),
         ("4 kHz, delay 2, gain 0.4", ["xao.rate_hz=4000.0", "xao.delay_frames=2", "xao.gain=0.4"]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", help="folder of budget_loops.md (default <store>-loops)")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args(argv)
    from ristretto_grid.analysis import budget as B
    from ristretto_grid.grid.sweeper import Sweep
    from ristretto_grid.grid.store import open_store

    ov = [o for o in args.overrides if not o.startswith("grid=")]
    keys = {o.split("=", 1)[0] for o in ov}
    ov = [f"{k}={v}" for k, v in (("condition", "p50"), ("airmass", "1.25")) if k not in keys] + ov
    budgets = {}
    store = None
    for name, loop in LOOPS:
        sw = Sweep(["grid=budget", *ov, *loop], extend=True)
        print(f"budget_loops: {name}: {len(sw.plan.points)} runs -> {sw.store_path}", file=sys.stderr, flush=True)
        res = sw.run(progress=False, log=lambda s: print(s, file=sys.stderr, flush=True))
        store = res.store
        ds = open_store(res.store)
        ids = {p.run_id for p in sw.plan.points}
        keep = [i for i, r in enumerate(np.asarray(ds["run"].values).tolist()) if str(r) in ids]
        ds = ds.isel(run=keep)
        b = B.budget(ds)
        full = next(p for p in sw.plan.points if B.variant_names_of_config(p.config) == "full")
        b.fourier = B.fourier_terms(full.config, n_modes=int(ds.sizes.get("mode", 0)))
        budgets[name] = b
    out = Path(args.out) if args.out else Path(str(store).rstrip("/") + "-loops")
    out.mkdir(parents=True, exist_ok=True)
    for name, b in budgets.items():
        sub = out / name.replace(", ", "_").replace(" ", "")
        sub.mkdir(exist_ok=True)
        (sub / "budget.md").write_text(B.budget_text(b) + "\n")
        fig = B.budget_figure(b)
        fig.savefig(sub / "budget.png", dpi=110)
    text = B.loops_text(budgets, " ".join(ov))
    (out / "budget_loops.md").write_text(text + "\n")
    print(text)
    print(f"budget_loops: written to {out}/budget_loops.md", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

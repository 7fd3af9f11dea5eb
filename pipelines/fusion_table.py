"""rho_star of the fusion grids (conf/grid/fusion*.yaml) per point, and paired differences.

    PYTHONPATH=. python3 pipelines/fusion_table.py STORE [STORE ...]

Per point (the varying coordinates): rho_star mean +- standard error over its ok seeds; per point
against the baseline of its condition and rate (fixed split, B-WFS on, today's flux,
integrator) the paired difference over the seeds both have
(same seed = same turbulence and noise streams); and the per-mode residual variance of the
mode bins 1-10, 11-30, 31-100, 101-1000 relative to the baseline's (paired ratio of sums).
"""
from __future__ import annotations

import sys

import numpy as np
import xarray as xr
import yaml

BINS = [(0, 10), (10, 30), (30, 100), (100, 1000)]


def label(cfg: dict) -> tuple:
    x = cfg["xao"]
    law = x["controller"] if x["controller"] != "iir" else "iir" + str(x["iir_gain"])
    ex = x.get("fusion_exclude_rwfs") or []
    fusion = x.get("fusion", "split") + (f"-R{min(ex)}..{max(ex)}" if ex else "")
    return (cfg["condition"]["name"] if "name" in cfg["condition"] else str(cfg["condition"]),
            x["rate_hz"], x["bwfs"]["enabled"], fusion, x.get("flux_split"), law)


def main(paths) -> None:
    rows = {}
    for p in paths:
        ds = xr.open_zarr(p)
        for i in range(ds.sizes["run"]):
            if str(ds.status.values[i]) != "ok":
                continue
            cfg = yaml.safe_load(str(ds.config_yaml.values[i]))
            rows.setdefault(label(cfg), {})[int(cfg["seed"])] = (float(ds.rho_star_mean.values[i]),
                                                                 np.asarray(ds.mode_residual_var.values[i]))
    bases = {(k[0], k[1]): k for k in rows if k[2] and k[3] == "split" and k[4] is None and k[5] == "integrator"}
    print("condition rate_hz bwfs fusion(-R: R-WFS excluded on) flux_split law | rho_star mean +- SE (n) | paired diff vs baseline +- SE"
          " | mode-bin variance ratio vs baseline (1-10, 11-30, 31-100, 101-)")
    for k, seeds in sorted(rows.items(), key=lambda kv: str(kv[0])):
        v = np.array([s[0] for s in seeds.values()])
        se = v.std(ddof=1) / np.sqrt(v.size) if v.size > 1 else float("nan")
        out = f"{k} | {v.mean():.3e} +- {se:.2e} ({v.size})"
        base = bases.get((k[0], k[1]))
        if base is not None and k != base:
            common = sorted(set(seeds) & set(rows[base]))
            if len(common) >= 2:
                d = np.array([seeds[s][0] - rows[base][s][0] for s in common])
                out += f" | {d.mean():+.2e} +- {d.std(ddof=1) / np.sqrt(d.size):.1e} ({d.size})"
                ratios = []
                for a, b in BINS:
                    r = np.array([np.nansum(seeds[s][1][a:b]) / np.nansum(rows[base][s][1][a:b]) for s in common])
                    ratios.append(f"{r.mean():.2f}+-{r.std(ddof=1) / np.sqrt(r.size):.2f}")
                out += " | " + " ".join(ratios)
        print(out)


if __name__ == "__main__":
    main(sys.argv[1:])

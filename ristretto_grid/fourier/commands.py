"""``ristretto-grid fourier [overrides] [--json]``: the Fourier model of one configuration.

Prints the WFE of every error term at each science wavelength, the Strehl ratios and the
couplings (outer-fiber means per wavelength, and the figures of merit); ``--json`` prints one
JSON object instead.
"""
from __future__ import annotations

import json
import math
import warnings
from typing import Any, Dict

import numpy as np

from .. import record
from ..config import compose
from .model import TERMS, FourierModel, FourierResult


def _f(v: float) -> Any:
    v = float(v)
    return v if math.isfinite(v) else None


def result_dict(res: FourierResult, model: FourierModel) -> Dict[str, Any]:
    """JSON-friendly summary of a Fourier result (None where there is no value, e.g. the
    couplings with ``piaan.enabled=false``)."""
    with warnings.catch_warnings():   # all-NaN couplings (no PIAAN): None, not a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        return _result_dict(res, model)


def _result_dict(res: FourierResult, model: FourierModel) -> Dict[str, Any]:
    wl = [f"{w * 1e9:.0f}nm" for w in res.wavelengths_m]
    rs = float(np.nanmean(res.rho_star[1:]))
    rp = float(np.nanmean(res.rho_planet[1:]))
    return {
        "model": "fourier",
        "wavelengths_nm": [float(w * 1e9) for w in res.wavelengths_m],
        "wfe_terms_nm": {t: dict(zip(wl, map(_f, res.wfe_terms_nm[t]))) for t in TERMS},
        "wfe_nm": dict(zip(wl, map(_f, res.wfe_nm))),
        "wfe_low_order_nm": dict(zip(wl, map(_f, res.wfe_low_order_nm))),
        "wfe_open_loop_nm": _f(res.wfe_open_loop_nm),
        "strehl": dict(zip(wl, map(_f, res.strehl))),
        "rho_star_outer": dict(zip(wl, map(_f, np.nanmean(res.rho_star[1:], axis=0)))),
        "rho_planet_outer": dict(zip(wl, map(_f, np.nanmean(res.rho_planet[1:], axis=0)))),
        "rho_star_central": dict(zip(wl, map(_f, res.rho_star[0]))),
        "rho_star_mean": _f(rs),
        "rho_planet_mean": _f(rp),
        "relative_integration_time": _f(record.relative_integration_time(rs, rp)),
        "info": {k: (_f(v) if isinstance(v, (int, float, np.floating)) else v) for k, v in res.info.items()},
    }


def _n(v: Any, fmt: str) -> str:
    """``v`` formatted with ``fmt``, or a dash (right-aligned to its width) when there is no
    value (None: e.g. the B-WFS noise gain of a configuration without a B-WFS)."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        width = fmt.split(".")[0]
        return format("-", f">{width}") if width.isdigit() else "-"
    return format(v, fmt)


def _mul(v: Any, k: float) -> Any:
    return None if v is None else v * k


def format_result(d: Dict[str, Any]) -> str:
    wl = list(d["strehl"].keys())
    lines = ["Fourier (PSD) model", f"  {'term [nm RMS]':<20s}" + "".join(f"{w:>10s}" for w in wl)]
    for t in TERMS:
        lines.append(f"  {t:<20s}" + "".join(f"{_n(d['wfe_terms_nm'][t][w], '10.1f')}" for w in wl))
    lines.append(f"  {'total':<20s}" + "".join(f"{_n(d['wfe_nm'][w], '10.1f')}" for w in wl))
    lines.append(f"  {'low order (<3 c/p)':<20s}" + "".join(f"{_n(d['wfe_low_order_nm'][w], '10.1f')}" for w in wl))
    lines.append(f"  {'strehl':<20s}" + "".join(f"{_n(d['strehl'][w], '10.3f')}" for w in wl))
    if d["rho_star_mean"] is not None:
        lines.append(f"  {'rho_star (outer)':<20s}" + "".join(f"{_n(d['rho_star_outer'][w], '10.2e')}" for w in wl))
        lines.append(f"  {'rho_planet (outer)':<20s}" + "".join(f"{_n(d['rho_planet_outer'][w], '10.3f')}" for w in wl))
        lines.append(f"  {'rho_star (central)':<20s}" + "".join(f"{_n(d['rho_star_central'][w], '10.3f')}" for w in wl))
        lines.append(f"  rho_star_mean {_n(d['rho_star_mean'], '.3e')} (requirement <= 1e-4), "
                     f"rho_planet_mean {_n(d['rho_planet_mean'], '.3f')} (>= 0.5), "
                     f"relative integration time {_n(d['relative_integration_time'], '.2f')}")
    i = d["info"]
    lines.append(f"  open-loop WFE {_n(d['wfe_open_loop_nm'], '.0f')} nm; r0(500 nm, line of sight) "
                 f"{_n(_mul(i.get('r0_500_m'), 100), '.1f')} cm, v_eff {_n(i['v_eff_mps'], '.1f')} m/s, tau0 {_n(_mul(i.get('tau0_s'), 1e3), '.2f')} ms")
    lines.append(f"  noise gain R-WFS {_n(i['noise_gain_rwfs'], '.3f')}, B-WFS {_n(i['noise_gain_bwfs'], '.3f')}; "
                 f"photons/subap/frame R {_n(i['photons_per_subap_rwfs'], '.1f')}, B {_n(i['photons_per_subap_bwfs'], '.1f')}")
    lines.append(f"  coupling: {i['coupling_model']}; evaluated in {_n(_mul(i.get('eval_s'), 1e3), '.0f')} ms")
    return "\n".join(lines)


def fourier_main(args: Any) -> int:
    """Entry point of ``ristretto-grid fourier``: ``args.overrides`` (Hydra), ``args.json``."""
    cfg = compose(list(getattr(args, "overrides", []) or []))
    model = FourierModel(cfg)
    ok, why = model.stable()
    if not ok:
        msg = {"model": "fourier", "status": record.STATUS_DIVERGED, "reason": why}
        print(json.dumps(msg) if getattr(args, "json", False) else f"Fourier model: {why}")
        return 1
    res = model.evaluate()
    d = result_dict(res, model)
    print(json.dumps(d, indent=2) if getattr(args, "json", False) else format_result(d))
    return 0

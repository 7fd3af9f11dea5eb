"""The LWE scan (conf/grid/lwe_scan.yaml, lwe_scan_quick.yaml): rho_star against the LWE step
amplitude, one line per cooling width, with the HODM's fitting floor beside it.

A run's **amplitude** is ``lwe.amplitude_m`` [m RMS], its **width** ``lwe.cooling_width_m`` [m]
(``inf``: petal piston), its **panel** the condition (``no atmosphere`` for ``atmosphere.enabled=false``,
the LWE alone) with the petal modes (``xao.petal_modes``) and the gain mode (``xao.gain_mode``).
Per panel, width and amplitude: rho_star (mean over the outer fibers and the science wavelengths)
and its floor ``rho_star_lwe_fit`` (the leak of what the HODM cannot fit of the LWE alone,
control/fitting_floor.py) over the ``ok`` runs, mean and standard error ``std(ddof=1) / sqrt(n)``,
and their ratio (ratio of the means). A key that is not a run coordinate is read from the runs'
stored configs, else its schema default.

``scan_figure(ds)``: one panel per (condition, petal modes, gains), x = amplitude [um], y = rho_star
(log), solid = the loop, dashed = the floor, colour = width, mean ± SE; in red at the bottom, the
diverged runs of each amplitude (all widths together). ``scan_table(ds)``: the same
numbers as Markdown. ``scan_report(ds, out)`` writes ``lwe_scan.png`` and ``lwe_scan.md``;
``pipelines/lwe_report`` calls it for a store with an ``lwe.amplitude_m`` axis.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np

from ..grid.expand import coord_name
from ..grid.store import load_config_yaml
from .figures import _colors
from .tables import mean_se, outer_mean, statuses, str_values


def _phase_label(rad: float) -> str:
    fr = Fraction(float(rad) / math.pi).limit_denominator(64)
    if abs(float(fr) * math.pi - float(rad)) < 1e-9 and fr > 0:
        num = "" if fr.numerator == 1 else str(fr.numerator)
        return f"{num}π" + ("" if fr.denominator == 1 else f"/{fr.denominator}")
    return f"{float(rad):.3g} rad"


def bwfs_type_label(kind: str, phase_rad: float, enabled: bool = True) -> str:
    """``Zernike π/8``, ``Zernike π/2``, ``pyramid`` (``no B-WFS`` when disabled)."""
    if not enabled:
        return "no B-WFS"
    if str(kind) == "zernike":
        return f"Zernike {_phase_label(phase_rad)}"
    return str(kind)


def gate_label(gate: float) -> str:
    return "gate off" if float(gate) == 0.0 else f"gate {float(gate):g}"


NO_ATMOSPHERE = "no atmosphere"
_NOT_DONE = "not done"
AMPLITUDE_KEY = "lwe.amplitude_m"
_KEYS = {"amplitude": (AMPLITUDE_KEY, None), "width": ("lwe.cooling_width_m", 0.2),
         "condition": ("condition.name", "p50"), "atmosphere": ("atmosphere.enabled", True),
         "petal": ("xao.petal_modes", 0), "gain_mode": ("xao.gain_mode", "fixed")}


def is_scan(ds: Any) -> bool:
    """A store of the LWE scan: ``lwe.amplitude_m`` is one of its run coordinates."""
    return coord_name(AMPLITUDE_KEY) in ds.coords


def config_values(ds: Any, keys: Mapping[str, Tuple[str, Any]], missing: Tuple[str, ...] = ("",),
                  coords: Optional[Mapping[str, str]] = None) -> Dict[str, List[Any]]:
    """Per run, each ``name: (config path, default)`` of ``keys``: the run coordinate (or the one
    ``coords`` names), else the value in the run's stored config, else the default (also for
    None and the strings of ``missing``)."""
    n = ds.sizes["run"]
    texts = str_values(ds["config_yaml"].values) if "config_yaml" in ds else [""] * n
    parsed: Dict[str, Any] = {}

    def from_config(i: int, path: str) -> Any:
        t = texts[i]
        if not t:
            return None
        if t not in parsed:
            try:
                parsed[t] = load_config_yaml(t)
            except Exception:   # noqa: BLE001 - an unreadable config: the default stands
                parsed[t] = None
        node = parsed[t]
        for part in path.split("."):
            if not isinstance(node, dict) or part not in node:
                return None
            node = node[part]
        return node

    out: Dict[str, List[Any]] = {}
    for name, (path, default) in keys.items():
        c = (coords or {}).get(name, coord_name(path))
        c = c if c in ds.coords else coord_name(path)
        vals = np.asarray(ds[c].values).tolist() if c in ds.coords else [from_config(i, path) for i in range(n)]
        out[name] = [default if v is None or (isinstance(v, str) and v in missing) else v for v in vals]
    return out


def _values(ds: Any) -> Dict[str, List[Any]]:
    out = config_values(ds, _KEYS, missing=("", "null"))
    out["amplitude"] = [float(v) if v is not None else math.nan for v in out["amplitude"]]
    out["width"] = [float(v) for v in out["width"]]
    out["petal"] = [int(v) for v in out["petal"]]
    out["atmosphere"] = [str(v).strip().lower() in ("true", "1", "1.0") for v in out["atmosphere"]]
    return out


@dataclass
class ScanCell:
    panel: str
    width_m: float
    amplitude_m: float
    rho: Tuple[float, float, int]        # (mean, SE, n ok)
    floor: Tuple[float, float, int]
    n_runs: int
    n_diverged: int

    @property
    def ratio(self) -> float:
        return self.rho[0] / self.floor[0] if self.floor[0] > 0 else math.nan


def width_label(w: float) -> str:
    return "petal piston (inf)" if math.isinf(w) else f"{w:g} m"


def scan_cells(ds: Any) -> List[ScanCell]:
    """The cells of the scan (module docstring), sorted by panel, width, amplitude."""
    v = _values(ds)
    st = statuses(ds)
    rho = np.asarray(outer_mean(ds, "rho_star").values, float)
    fl = (np.asarray(outer_mean(ds, "rho_star_lwe_fit").values, float)
          if ("rho_star_lwe_fit" in ds or "rho_star_lwe_fit_mean" in ds) else np.full(ds.sizes["run"], np.nan))
    groups: Dict[tuple, List[int]] = {}
    for i in range(ds.sizes["run"]):
        cond = v["condition"][i] if v["atmosphere"][i] else NO_ATMOSPHERE
        panel = f"{cond}, petal modes {v['petal'][i]}, {v['gain_mode'][i]} gains"
        groups.setdefault((panel, v["width"][i], v["amplitude"][i]), []).append(i)
    cells = []
    for (panel, w, a), idx in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2])):
        ok = [i for i in idx if st[i] == "ok"]
        cells.append(ScanCell(panel, w, a, mean_se(rho[ok]), mean_se(fl[ok]), len(idx),
                              sum(1 for i in idx if st[i] == "diverged")))
    return cells


def _fmt(m: Tuple[float, float, int]) -> str:
    if not np.isfinite(m[0]):
        return "—"
    return f"{m[0]:.2e} ± {m[1]:.1e}" if np.isfinite(m[1]) else f"{m[0]:.2e}"


def scan_table(ds: Any) -> str:
    """Markdown table of :func:`scan_cells`."""
    rows = ["| panel | width | amplitude [um RMS] | rho_star (mean ± SE) | floor rho_star_lwe_fit | ratio | ok / runs | diverged |",
            "|---|---|---|---|---|---|---|---|"]
    for c in scan_cells(ds):
        rows.append(f"| {c.panel} | {width_label(c.width_m)} | {c.amplitude_m * 1e6:g} | {_fmt(c.rho)} | "
                    f"{_fmt(c.floor)} | {c.ratio:.2f} | {c.rho[2]} / {c.n_runs} | {c.n_diverged} |")
    return "\n".join(rows)


def scan_figure(ds: Any):
    """The figure of the module docstring."""
    import matplotlib.pyplot as plt  # local: only when a figure is drawn

    cells = scan_cells(ds)
    panels = sorted({c.panel for c in cells})
    widths = sorted({c.width_m for c in cells})
    colors = dict(zip(widths, _colors(len(widths))))
    ncol = min(2, len(panels))
    nrow = int(math.ceil(len(panels) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(5.5 * ncol, 3.8 * nrow), squeeze=False, sharey=True,
                             layout="constrained")
    for ax, panel in zip(axes.ravel(), panels):
        for w in widths:
            cs = [c for c in cells if c.panel == panel and c.width_m == w]
            if not cs:
                continue
            a = np.array([c.amplitude_m for c in cs]) * 1e6
            for attr, style, lab in (("rho", "-o", width_label(w)), ("floor", "--", None)):
                m = np.array([getattr(c, attr)[0] for c in cs])
                se = np.nan_to_num(np.array([getattr(c, attr)[1] for c in cs]))
                ax.errorbar(a, m, yerr=se, fmt=style, color=colors[w], ms=4, capsize=2, label=lab)
        ax.set_xscale("log")
        ax.set_yscale("log")
        amps = sorted({c.amplitude_m * 1e6 for c in cells if c.panel == panel})
        for a in amps:                    # the diverged runs of each amplitude, all widths together
            cs = [c for c in cells if c.panel == panel and c.amplitude_m * 1e6 == a]
            nd = sum(c.n_diverged for c in cs)
            if nd:
                ax.text(a, 0.03, f"{nd}/{sum(c.n_runs for c in cs)}\ndiverged", color="C3", fontsize=7,
                        ha="center", va="bottom", transform=ax.get_xaxis_transform())
        ax.set_xticks(amps, [f"{a:g}" for a in amps])
        ax.set_xlim(min(amps) / 1.3, max(amps) * 1.3)
        ax.minorticks_off()
        ax.set_title(panel, fontsize=9)
        ax.set_xlabel("LWE step amplitude [um RMS]")
        ax.set_ylabel("rho_star (outer fibers)")
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes.ravel()[len(panels):]:
        ax.set_visible(False)
    axes.ravel()[0].legend(fontsize=7, title="width (solid: loop; dashed: floor)", title_fontsize=7)
    fig.suptitle("rho_star against the LWE amplitude, with the HODM fitting floor (mean ± SE over seeds)", fontsize=10)
    return fig


def write_report(ds: Any, out_dir: Any, name: str, figure: Any, title: str, alt: str, body: List[str],
                 dpi: int = 110) -> Path:
    """Write ``name.png`` (``figure(ds)``) and ``name.md`` into ``out_dir``: ``title``, the runs by
    status and the seeds, the figure, then the lines ``body``."""
    import matplotlib  # local: selects the Agg backend, and only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # local: as above

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig = figure(ds)
    fig.savefig(out / f"{name}.png", dpi=dpi)
    plt.close(fig)
    seeds = sorted({int(s) for s in np.asarray(ds["seed"].values).tolist()}) if "seed" in ds.coords else []
    st = [str(s) for s in statuses(ds)]
    counts = {k: st.count(k) for k in sorted(set(st))}
    text = [f"# {title}", "",
            f"{ds.sizes['run']} runs ({', '.join(f'{v} {k or _NOT_DONE}' for k, v in counts.items())}); seeds {seeds}.", "",
            f"![{alt}]({name}.png)", "", *body]
    (out / f"{name}.md").write_text("\n".join(text))
    return out


def scan_report(ds: Any, out_dir: Any, store_path: str = "", dpi: int = 110) -> Path:
    """Write ``lwe_scan.png`` and ``lwe_scan.md`` into ``out_dir``."""
    return write_report(ds, out_dir, "lwe_scan", scan_figure, f"LWE scan: {Path(store_path).name or 'store'}",
                        "rho_star against the LWE amplitude",
                        ["Solid: the closed loop; dashed: the floor (the leak of the HODM's least-squares fit residual "
                         "of the LWE alone). Ratio: rho_star / floor (ratio of the means).", "", scan_table(ds), ""],
                        dpi=dpi)

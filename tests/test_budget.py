"""The error budget of one configuration: terms by removal paired by
seed, and the per-mode-bin comparison with the Fourier model's modal projection."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ristretto_grid.analysis import budget as B
from ristretto_grid.analysis.testing import write_store
from ristretto_grid.grid.store import open_store

N_MODES = 50          # the fake runner's record has min(n_modes, 50) modes
NOISE_NM2 = 4.0       # noise variance per mode [nm^2], times (1 + 0.1 seed)
LAG_NM2 = 1.5         # servo-lag variance per mode [nm^2]


def _mode_var(config) -> np.ndarray:
    seed = int(config["seed"])
    v = np.full(N_MODES, 2.0)                      # what every variant keeps
    if config["noise"]["rwfs"]:
        v = v + NOISE_NM2 * (1 + 0.1 * seed)
    if not config["ablation"]["lag_free"]:
        v = v + LAG_NM2
    return v


def _modify(point, rec):
    rec = rec.copy(deep=True)
    rec["mode_residual_var"] = ("mode", _mode_var(point.config))
    return rec


@pytest.fixture(scope="module")
def budget_ds(tmp_path_factory):
    path = write_store(tmp_path_factory.mktemp("budget") / "b.zarr",
                       ["grid=budget", "condition=p50", "airmass=1.25"], modify=_modify)
    return open_store(path)


def test_budget_terms_by_removal_per_mode_bin(budget_ds):
    b = B.budget(budget_ds)
    assert b.seeds == [1, 2, 3] and not b.missing
    assert b.mode_bins == [(1, 10), (11, 30), (31, 50)]
    sizes = np.array([10, 20, 20])
    seeds = np.array([1, 2, 3])
    full = b.variants["full"]["mode_bins_nm2"]
    per_seed = (2.0 + NOISE_NM2 * (1 + 0.1 * seeds[:, None]) + LAG_NM2) * sizes
    np.testing.assert_allclose(full.mean, per_seed.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(full.se, per_seed.std(axis=0, ddof=1) / math.sqrt(3), rtol=1e-9)
    # noise: full - no_noise_rwfs... the "noise" term removes both sensors' noise (no_noise)
    noise = NOISE_NM2 * (1 + 0.1 * seeds[:, None]) * sizes
    np.testing.assert_allclose(b.terms["noise"]["mode_bins_nm2"].mean, noise.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(b.terms["servo_lag"]["mode_bins_nm2"].mean, LAG_NM2 * sizes, rtol=1e-12)
    assert np.all(b.terms["servo_lag"]["mode_bins_nm2"].se < 1e-9)      # the same at every seed
    np.testing.assert_allclose(b.variants["floor"]["mode_bins_nm2"].mean, 2.0 * sizes, rtol=1e-12)


def test_budget_text_has_the_modal_table_beside_the_fourier_bins(budget_ds):
    b = B.budget(budget_ds)
    b.fourier = {"wfe_term_nm": {}, "wfe_nm": 1.0, "wfe_low_order_nm": 1.0, "rho_star_mean": 1e-4,
                 "mode_bins_nm2": {"aliasing": np.array([1.0, 2.0, 3.0]), "servo_lag": np.array([10.0, 20.0, 30.0]),
                                   "noise": np.array([50.0, 100.0, 100.0])}}
    text = B.budget_text(b)
    assert "| | modes 1-10 | modes 11-30 | modes 31-50 |" in text
    assert "| Fourier aliasing + servo_lag + noise | 61 | 122 | 133 |" in text
    full = b.variants["full"]["mode_bins_nm2"].mean
    ratio = " | ".join(f"{x:.2f}" for x in full / np.array([61.0, 122.0, 133.0]))
    assert f"| e2e full / Fourier sum | {ratio} |" in text


def test_fourier_mode_bins_add_up_to_the_fourier_terms():
    """The Fourier terms inside the controlled modes lie wholly in the KL-mode bins: their sum is
    the term's variance (fitting is mostly beyond the last mode)."""
    from ristretto_grid.config import compose, to_plain
    from ristretto_grid.fourier.model import FourierModel

    cfg = to_plain(compose(["condition=p50", "airmass=1.25", "fidelity=quick"]))
    n = int(cfg["fidelity"]["n_modes"])
    fb = B.fourier_mode_bins(cfg, B.mode_bins(n))
    res = FourierModel(cfg).evaluate()
    for t in B.MODAL_FOURIER_TERMS:
        assert fb[t].sum() == pytest.approx(float(res.wfe_terms_nm[t][0]) ** 2, rel=1e-6), t
    assert fb["fitting"].sum() < 0.05 * float(res.wfe_terms_nm["fitting"][0]) ** 2


def test_loops_text_puts_the_loop_settings_side_by_side(budget_ds):
    b = B.budget(budget_ds)
    b.fourier = {"wfe_term_nm": {"noise": np.full(5, 20.0), "servo_lag": np.full(5, 5.0)}, "wfe_nm": 70.0,
                 "wfe_low_order_nm": 9.0, "rho_star_mean": 1.5e-4,
                 "mode_bins_nm2": {"aliasing": np.zeros(3), "servo_lag": np.array([10.0, 20.0, 20.0]),
                                   "noise": np.array([40.0, 80.0, 80.0])}}
    text = B.loops_text({"2 kHz": b, "4 kHz": b}, "p50")
    assert "| term | 2 kHz | 4 kHz |" in text
    assert "| noise: Fourier noise [nm] | 20.0 | 20.0 |" in text
    assert "| full: Fourier total [nm] | 70.0 | 70.0 |" in text
    full = b.variants["full"]["mode_bins_nm2"].mean / np.array([50.0, 100.0, 100.0])
    noise = b.terms["noise"]["mode_bins_nm2"].mean / np.array([40.0, 80.0, 80.0])
    row = " | ".join(f"{x:.2f}" for x in full) + " | " + " | ".join(f"{x:.2f}" for x in noise)
    assert f"| 2 kHz | {row} |" in text
    # the ideal sensor's noise (ideal_sensor - ideal_sensor_no_noise) against the Fourier noise
    assert "Noise of the ideal sensor" in text
    assert f"| 2 kHz | {' | '.join(f'{x:.2f}' for x in noise)} |" in text.split("Noise of the ideal sensor")[1]

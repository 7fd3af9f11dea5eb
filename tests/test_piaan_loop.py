"""PIAAN couplings inside the closed loop at fidelity=quick."""
from __future__ import annotations

import numpy as np

from ristretto_grid.config import as_structured, compose
from ristretto_grid.control.loop import Loop
from ristretto_grid.instrument import Instrument
from ristretto_grid.simulate import simulate


def test_stored_average_is_mean_of_instantaneous_couplings(monkeypatch):
    cfg = compose(["duration_s=0.04", "xao.t_switch_s=0.02", "piaan.decimation=2"])
    c = as_structured(cfg)
    inst = Instrument.build(cfg)
    seen = []
    orig = inst.ifu.couple

    def spy(phase):
        s, p = orig(phase)
        seen.append((s.copy(), p.copy()))
        return s, p

    monkeypatch.setattr(inst.ifu, "couple", spy)
    out = Loop.from_config(inst, c, 0.04).run()
    assert len(seen) > 5
    s_mean = np.mean([s for s, _ in seen], axis=0)
    p_mean = np.mean([p for _, p in seen], axis=0)
    np.testing.assert_allclose(out["rho_star"], s_mean, rtol=1e-12)
    np.testing.assert_allclose(out["rho_planet"][1:], p_mean[1:], rtol=1e-12)
    assert np.all(np.isnan(out["rho_planet"][0]))


def test_closed_loop_coupling_vs_flat_wavefront():
    ds = simulate(compose(["condition=p50", "duration_s=0.06", "xao.t_switch_s=0.03"]))
    assert str(ds.status.values) == "ok", str(ds.reason.values)
    inst = Instrument.build(compose(["condition=p50"]))
    flat_s, flat_p = inst.ifu.flat_coupling()
    rs = ds.rho_star.values
    rp = ds.rho_planet.values
    # residual turbulence scatters star light into the outer fibers and removes planet light
    assert np.all(rs[1:].mean(axis=0) > flat_s[1:].mean(axis=0))
    assert np.all(rp[1:].mean(axis=0) < flat_p[1:].mean(axis=0))
    # record schema: units and long names on every variable, wavelengths in metres
    for name, var in ds.data_vars.items():
        assert "units" in var.attrs and "long_name" in var.attrs, name
    assert ds.wavelength.attrs["units"] == "m"
    np.testing.assert_allclose(ds.wavelength.values, [620e-9, 675e-9, 730e-9, 785e-9, 840e-9])
    assert bool(ds.fiber_is_central.values[0]) and not ds.fiber_is_central.values[1:].any()
    # long-exposure PSF at 730 nm: peak (normalised to the unaberrated one) ~ Marechal Strehl
    psf = ds.psf_730.values
    s730 = float(ds.strehl.sel(wavelength=730e-9))
    assert psf.max() < 1.0 and abs(psf.max() - s730) < 0.1, (psf.max(), s730)
    assert psf[psf.shape[0] // 2, psf.shape[1] // 2] == psf.max()
    rel = float(ds.relative_integration_time)
    expect = (float(ds.rho_star_mean) / 1e-4) * (0.5 / float(ds.rho_planet_mean)) ** 2
    np.testing.assert_allclose(rel, expect, rtol=1e-12)

"""Telemetry on request (``record.telemetry``) and the temporal PSDs' petal-mode bin."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from ristretto_grid import config as C
from ristretto_grid import record as rrec

#: a short run that passes through the modulated bootstrap (0-30 ms), the R-WFS alone and the
#: B-WFS hand-over (40 ms): 240 frames at 4 kHz, telemetry every 7 frames
SHORT = ["duration_s=0.06", "xao.t_switch_s=0.04", "xao.rwfs_min_optical_gain=0"]
EVERY = 7


def _loop_run(overrides, observe=None):
    from ristretto_grid.control.loop import Loop
    from ristretto_grid.instrument import Instrument

    spec = C.resolve(C.compose(overrides))
    inst = Instrument.build(spec)
    loop = Loop.from_config(inst, spec)
    if observe is not None:
        loop.observers.append(lambda f: observe(loop, f))
    return inst, loop, loop.run()


@pytest.fixture(scope="module")
def runs():
    """The same short run without and with telemetry; the second one's per-frame truth."""
    _, _, off = _loop_run(SHORT)
    truth = {"residual": {}, "meas": {}, "state": {}}
    holder = {}

    def observe(loop, f):
        inst = loop.inst
        sel = np.asarray(loop.settings.telemetry_modes)
        truth["state"][f.k] = loop.ctrl.state_m()[sel].copy()
        if f.k % EVERY == 0:
            truth["residual"][f.k] = inst.projection.weighted[sel] @ f.residual_m[inst.rows.rwfs]
            truth["meas"][f.k] = loop._meas[sel].copy()
        holder["delay"] = loop.ctrl.delay_frames

    inst, loop, on = _loop_run(SHORT + ["record.telemetry=true", f"record.telemetry_every_frames={EVERY}",
                                        "record.telemetry_modes=[1-40,77]"], observe)
    return {"off": off, "on": on, "truth": truth, "inst": inst, "loop": loop, "delay": holder["delay"]}


def test_telemetry_is_off_by_default_and_keeps_the_run_identity():
    base = C.compose([])
    assert C.resolve(base).config.record.telemetry is False
    # off, whatever its other keys say: the same run and instrument identities as without the block
    off = C.compose(["record.telemetry_every_frames=3", "record.telemetry_modes=[1-5]"])
    assert C.run_id(off) == C.run_id(base) and C.instrument_id(off) == C.instrument_id(base)
    assert "record" not in C.physics_dict(base)
    on = C.compose(["record.telemetry=true"])
    assert C.run_id(on) != C.run_id(base) and C.instrument_id(on) == C.instrument_id(base)
    assert "telemetry" not in C.memory_estimate(base)
    assert C.memory_estimate(on)["telemetry"] > 0


def test_off_has_no_telemetry_and_on_leaves_every_other_variable_bit_identical(runs):
    off, on = runs["off"], runs["on"]
    assert not [k for k in off if k.startswith("telemetry") or k.startswith("_telemetry")]
    timing = {"wall_s", "ms_per_frame"}
    for k, v in off.items():
        if k in timing:
            continue
        assert k in on
        a, b = np.asarray(v), np.asarray(on[k])
        assert a.dtype == b.dtype and a.shape == b.shape, k
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), k


def test_telemetry_shapes_times_and_modes(runs):
    on, loop = runs["on"], runs["loop"]
    n_frames = loop.n_frames
    n_s = (n_frames - 1) // EVERY + 1
    assert np.allclose(on["_telemetry_time_s"], np.arange(n_s) * EVERY / loop.settings.rate_hz, rtol=0, atol=1e-12)
    assert list(on["_telemetry_mode"]) == list(range(1, 41)) + [77]
    for name in ("telemetry_residual", "telemetry_hodm", "telemetry_lodm", "telemetry_rwfs", "telemetry_bwfs"):
        assert on[name].shape == (n_s, 41) and on[name].dtype == np.float32, name
        assert rrec.VARIABLES[name][:2] == (("telemetry_time", "telemetry_mode"), "m")
    # before the hand-over (40 ms) the R-WFS (bootstrap) measures every mode, the B-WFS none; after
    # it the B-WFS owns modes 1-100 and the R-WFS's rows of them are skipped (NaN)
    t = on["_telemetry_time_s"]
    r, b = on["telemetry_rwfs"], on["telemetry_bwfs"]
    before, after = t < 0.04 - 1e-9, t >= 0.04 + 1e-9
    assert np.isfinite(r[before]).all() and np.isnan(b[before]).all()
    assert after.sum() >= 5 and np.isfinite(b[after]).all() and np.isnan(r[after]).all()
    # residuals of tens of nm, nothing NaN
    assert np.isfinite(on["telemetry_residual"]).all()
    assert 1e-10 < np.sqrt(np.mean(on["telemetry_residual"][-5:] ** 2)) < 1e-6


def test_stored_telemetry_is_the_loops_state_at_the_sample(runs):
    on, truth, d = runs["on"], runs["truth"], runs["delay"]
    ks = sorted(truth["residual"])
    assert len(ks) == on["telemetry_residual"].shape[0]
    for j, k in enumerate(ks):
        # the modal residual: the same float32 projection of the frame's residual OPD
        np.testing.assert_allclose(on["telemetry_residual"][j], truth["residual"][k], rtol=1e-6, atol=1e-15)
        # the HODM command of frame k: the law's state d frames earlier (zero before)
        want = truth["state"][k - d] if k >= d else np.zeros_like(truth["state"][k])
        np.testing.assert_allclose(on["telemetry_hodm"][j], want.astype(np.float32), rtol=1e-6, atol=1e-15)
        # before the hand-over the loop's measurement is the R-WFS's (bootstrap's) one
        t = k / runs["loop"].settings.rate_hz
        if t < 0.04 - 1e-9:
            r = on["telemetry_rwfs"][j]
            ok = np.isfinite(r)
            np.testing.assert_allclose(r[ok], truth["meas"][k][ok].astype(np.float32), rtol=1e-6, atol=1e-15)


def test_telemetry_record_and_store_round_trip(runs, tmp_path):
    # the record of simulate: coordinates and units; then a store mixing runs with and without it
    from ristretto_grid.analysis.testing import write_store
    from ristretto_grid.grid.store import load_config_yaml, open_store
    from ristretto_grid.grid.testing import fake_record

    def runner(config, progress=None):
        c = copy.deepcopy(config)
        if c["condition"]["name"] == "p10":
            c["record"]["telemetry"] = True
            c["record"]["telemetry_every_frames"] = 3
        return fake_record(c)

    path = write_store(tmp_path / "s.zarr", runner=runner)
    ds = open_store(path)
    assert set(ds["telemetry_residual"].dims) == {"run", "telemetry_time", "telemetry_mode"}
    assert ds["telemetry_residual"].attrs["units"] == "m" and ds["telemetry_residual"].dtype == np.float32
    with_t = (ds.condition == "p10").values
    assert with_t.sum() == 2 and (~with_t).sum() == 2
    assert np.isfinite(ds["telemetry_residual"].values[with_t]).all()
    assert np.isnan(ds["telemetry_residual"].values[~with_t]).all()
    for name in ("rho_star_mean", "wfe_nm", "contrast_2lod"):          # the other variables of every run
        assert np.isfinite(ds[name].values).all()
    # the values are those of the records
    i = int(np.flatnonzero(with_t)[0])
    rec = runner(load_config_yaml(str(ds.config_yaml.values[i])))
    n_s = rec.sizes["telemetry_time"]
    np.testing.assert_array_equal(ds["telemetry_hodm"].values[i, :n_s], rec["telemetry_hodm"].values)
    assert np.allclose(ds["telemetry_time"].values[:n_s], rec["telemetry_time"].values)

    # a real record (the short run above, as simulate builds it) in a store: chunked along time
    import zarr

    from ristretto_grid.grid.store.layout import TIME_CHUNKED_DIMS
    on = dict(runs["on"])
    coords = {"time": on.pop("_time"), "telemetry_time": on.pop("_telemetry_time_s"),
              "telemetry_mode": on.pop("_telemetry_mode")}
    keep = {k: v for k, v in on.items() if k.startswith("telemetry_")}
    rec = rrec.make_record({**keep, "status": "ok", "reason": "", "wfe_nm": 1.0}, C.SCIENCE_WAVELENGTHS_M,
                           coords=coords)
    assert rec["telemetry_time"].attrs["units"] == "s"
    path2 = write_store(tmp_path / "r.zarr", runner=lambda config, progress=None: rec)
    ds2 = open_store(path2)
    np.testing.assert_array_equal(ds2["telemetry_residual"].values[0], on["telemetry_residual"])
    np.testing.assert_array_equal(ds2["telemetry_bwfs"].values[0], on["telemetry_bwfs"])
    arr = zarr.open_group(str(path2), mode="r")["telemetry_residual"]
    assert arr.chunks[1] == TIME_CHUNKED_DIMS["telemetry_time"]


def test_validate_bounds_the_telemetry_and_parses_the_modes():
    with pytest.raises(C.ConfigError, match=r"record.telemetry_every_frames=1: the telemetry would hold .* MB"):
        C.compose(["record.telemetry=true", "record.telemetry_every_frames=1", "record.telemetry_modes=[1-1000]",
                   "duration_s=5.0"])
    with pytest.raises(C.ConfigError, match=r"record.telemetry_modes=.*start within 1..1000"):
        C.compose(["record.telemetry=true", "record.telemetry_modes=[1001-1100]"])
    with pytest.raises(C.ConfigError, match=r"record.telemetry_modes=.*'a-b'"):
        C.compose(["record.telemetry_modes=[tip]"])
    C.compose(["fidelity.n_modes=50", "xao.bwfs.last_mode=50"])      # off: the default modes need no check
    assert C.telemetry_mode_indices(["1-100"], 50, 0) == list(range(50))   # a range is clipped to the basis
    with pytest.raises(C.ConfigError, match=r"record.telemetry_every_frames=0"):
        C.compose(["record.telemetry_every_frames=0"])
    assert C.telemetry_mode_indices(["5", "1-3", "petal", "2"], 100, 3) == [0, 1, 2, 4, 100, 101, 102]
    assert C.telemetry_mode_indices(["1-100", "petal"], 1000, 0) == list(range(100))
    # the paper default: 5 s at 4 kHz every 10 frames, 100 modes, 5 variables (float32)
    lay = C.telemetry_layout(C._completed(C.to_plain(C.compose(["fidelity=paper", "record.telemetry=true"]))))
    assert lay == {"samples": 2000, "modes": 100, "variables": 5, "bytes": 2000 * 100 * 5 * 4}


def test_temporal_psd_petal_bin_takes_the_petal_modes():
    # 13 modes: 10 KL + 3 petal; a sinusoid in petal mode 12 shows in the petal bin only
    from types import SimpleNamespace

    from ristretto_grid.control.accumulators import TemporalPsdAccumulator
    from ristretto_grid.servo import rejection2

    rate, a, f0 = 2000.0, 3e-9, 125.0
    acc = TemporalPsdAccumulator(13, rate, segment=64, n_petal=3)
    assert acc.bins == [(0, 10), (10, 13)] and acc.labels == ["1-10", "petal"]
    m = np.zeros(13)
    for k in range(64 * 6):
        m[11] = a * np.sin(2 * np.pi * f0 * k / rate)
        acc.add(SimpleNamespace(averaging=True), m)
    out = acc.result()
    f = acc.frequencies_hz()
    assert list(out["_mode_bins"]) == ["1-10", "petal"]
    assert np.all(out["temporal_psd"][0] == 0.0)
    psd = out["temporal_psd"][1] * 3
    assert f[np.argmax(psd)] == pytest.approx(f0)
    assert np.sum(psd) * (f[1] - f[0]) == pytest.approx(a * a / 2, rel=0.05)
    gains = np.r_[np.full(10, 0.3), np.full(3, 0.5)]
    e2 = acc.rejection2(gains, 2, 0.0)
    np.testing.assert_allclose(e2[1], rejection2(f / rate, 0.5, 2, 0.0), rtol=1e-12)


def test_loop_with_petal_modes_has_a_petal_bin_at_the_loop_gain():
    # petal modes sensed by the B-WFS: their bin's rejection is the integrator's at xao.gain
    from ristretto_grid.servo import rejection2

    gain = 0.45
    inst, loop, out = _loop_run(["duration_s=0.1", "xao.t_switch_s=0.04", "xao.rwfs_min_optical_gain=0",
                                 "xao.petal_modes=3", f"xao.gain={gain}", "xao.bwfs.gain=0.5"])
    assert list(out["_mode_bins"]) == ["1-10", "11-100", "101-1000", "petal"]
    assert out["temporal_psd"].shape[0] == 4 and np.all(out["temporal_psd"][3] > 0)
    petal = list(range(inst.n_modes - 3, inst.n_modes))
    assert np.allclose(out["gain_bwfs"][petal], gain)
    f = out["_temporal_freq_hz"] / loop.settings.rate_hz
    np.testing.assert_allclose(out["rejection2"][3], rejection2(f, gain, loop.ctrl.delay_frames, loop.settings.leak),
                               rtol=1e-12)

"""The results store without Dask: layout, strings, status-last, growth, extend, cube."""
from __future__ import annotations

import json

import numpy as np
import pytest
import xarray as xr

from ristretto_grid import record as rrec
from ristretto_grid.grid.expand import expand
from ristretto_grid.grid.provenance import provenance
from ristretto_grid.grid.store import Store, cube, open_store
from ristretto_grid.grid.testing import fake_record


@pytest.fixture(scope="module")
def plan():
    # 2 conditions x 2 (delay, gain) x 2 rates: the fake record's time axis depends on the rate
    return expand(["grid=smoke", "xao.rate_hz=2000.0,4000.0"])


def _meta(i):
    return {"host": "h", "worker": "w", "start_time": "2026-01-01T00:00:00", "end_time": "2026-01-01T00:00:01",
            "run_wall_s": 1.5 + i, "attempts": 1, "code_version": "v1"}


def test_store_roundtrip_dims_coords_values_and_strings(plan, tmp_path):
    path = tmp_path / "s.zarr"
    st = Store.create(path, plan, provenance())
    assert len(st) == len(plan.points) == 8
    assert st.statuses() == [""] * 8
    recs = [fake_record(p.config) for p in plan.points]
    for i, r in enumerate(recs):
        assert st.check_record(r) is None
        assert st.write_run(i, r, _meta(i)) == "ok"
    ds = open_store(path)
    # dims: run, fiber, wavelength and the record's own (time grows to the longest run)
    assert ds.sizes["run"] == 8 and ds.sizes["fiber"] == 7 and ds.sizes["wavelength"] == 5
    n_t = [r.sizes["time"] for r in recs]
    assert len(set(n_t)) == 2 and ds.sizes["time"] == max(n_t)
    assert ds["rho_star"].dims == ("run", "fiber", "wavelength")
    np.testing.assert_allclose(ds["wavelength"].values, plan.points[0].config["piaan"]["wavelengths_m"])
    np.testing.assert_array_equal(ds["fiber_is_central"].values, np.arange(7) == 0)
    # coordinates along run: the swept parameters, from the resolved configs
    for name in ("condition", "seeing_arcsec", "wind_mps", "airmass", "rate_hz", "delay_frames", "gain", "seed"):
        assert name in ds.coords and ds[name].dims == ("run",)
    assert list(ds["condition"].values) == [p.config["condition"]["name"] for p in plan.points]
    np.testing.assert_array_equal(ds["gain"].values, [p.config["xao"]["gain"] for p in plan.points])
    assert list(ds["run"].values) == [p.run_id for p in plan.points]
    # values: exactly the records', NaN-padded where a run is shorter along time
    for i, r in enumerate(recs):
        np.testing.assert_array_equal(ds["rho_star"].values[i], r["rho_star"].values)
        assert float(ds["rho_star_mean"].values[i]) == float(r["rho_star_mean"].values)
        t = ds["wfe_nm_t"].values[i]
        np.testing.assert_array_equal(t[: r.sizes["time"]], r["wfe_nm_t"].values)
        assert np.isnan(t[r.sizes["time"]:]).all()
    # per-run time coordinates differ (two rates): kept 2-D; mode and psf are shared 1-D
    assert ds["run_time"].dims == ("run", "time")
    assert ds["mode"].dims == ("mode",) and ds["mode"].values[0] == 1
    np.testing.assert_allclose(ds["psf_y"].values, recs[0]["psf_y"].values)
    # strings: status, reason, config YAML; bookkeeping
    assert list(ds["status"].values) == ["ok"] * 8
    assert all(s == "" for s in ds["reason"].values)
    import yaml
    assert yaml.safe_load(ds["config_yaml"].values[3])["xao"]["rate_hz"] == plan.points[3].config["xao"]["rate_hz"]
    assert list(ds["attempts"].values) == [1] * 8
    np.testing.assert_allclose(ds["run_wall_s"].values, 1.5 + np.arange(8))
    assert json.loads(ds["record_attrs"].values[0])["runner"] == "ristretto_grid.grid.testing"
    # provenance attributes
    a = ds.attrs
    assert a["grid"]["name"] == "smoke" and a["cube_dims"] == ["condition", "delay_frames", "rate_hz"]
    assert {"numpy", "xarray", "zarr", "dask", "distributed", "hydra-core", "hcipy", "scipy"} <= set(a["package_versions"])
    assert a["code_version"] and isinstance(a["code_dirty"], bool) and a["created"]
    # format 2: every run variable in chunks of run_chunk runs, in one shard (8 runs < 10,000)
    g = Store.open(path, mode="r")
    assert g.format == 2 and g.run_chunk == 100 and g.run_shard == 100
    for name, arr in g.arrays().items():
        if arr.metadata.dimension_names[0] == "run":
            assert arr.chunks[0] == 100 and arr.shards[0] == 100, name
    # plain xarray reads it too (consolidated metadata is up to date)
    raw = xr.open_zarr(path)
    assert raw.sizes["run"] == 8 and "rho_star" in raw


@pytest.mark.filterwarnings("ignore:Mean of empty slice")     # record.failed_record of all-NaN couplings
def test_status_is_written_last_a_half_written_run_is_not_done(plan, tmp_path):
    path = tmp_path / "s.zarr"
    st = Store.create(path, plan, provenance())
    rec = fake_record(plan.points[0].config)
    st.write_run(0, rec, _meta(0))
    # a run whose data were written but whose status was not (client killed in between)
    st.write_run(1, fake_record(plan.points[1].config), _meta(1))
    st.write_status(1, "")
    assert Store.open(path).done() == {plan.points[0].run_id: "ok"}
    # rewriting that run with a failed record overwrites every variable (no stale numbers)
    failed = rrec.failed_record("failed", "boom", plan.points[1].config["piaan"]["wavelengths_m"])
    st = Store.open(path)
    assert st.write_run(1, failed, {"attempts": 2}) == "failed"
    ds = open_store(path)
    assert np.isnan(ds["rho_star"].values[1]).all() and np.isnan(ds["wfe_nm_t"].values[1]).all()
    assert ds["reason"].values[1] == "boom" and ds["status"].values[1] == "failed"
    assert ds["host"].values[1] == "" and ds["attempts"].values[1] == 2
    assert list(ds["status"].values[2:]) == [""] * 6


def test_invalid_records_are_described(plan, tmp_path):
    st = Store.create(tmp_path / "s.zarr", plan, provenance())
    rec = fake_record(plan.points[0].config)
    assert "not an xarray.Dataset" in st.check_record({"a": 1})
    assert "wavelengths" in st.check_record(rec.isel(wavelength=slice(0, 3)))
    bad = rec.copy()
    bad["status"] = "weird"
    assert "status 'weird'" in st.check_record(bad)


def test_extend_adds_runs_and_new_axis_coordinates(plan, tmp_path):
    path = tmp_path / "s.zarr"
    st = Store.create(path, plan, provenance())
    for i, p in enumerate(plan.points):
        st.write_run(i, fake_record(p.config), _meta(i))
    more = expand(["grid=smoke", "xao.rate_hz=2000.0,4000.0", "xao.leak=0.0,0.01"])
    new = [p for p in more.points if p.run_id not in set(st.run_ids)]
    assert len(new) == 8                    # leak=0.0 points are the stored ones
    st.add_points(new, more)
    ds = open_store(path)
    assert ds.sizes["run"] == 16
    assert list(ds["status"].values) == ["ok"] * 8 + [""] * 8
    # the new axis is a coordinate for old runs too (their value from their stored config)
    np.testing.assert_array_equal(ds["xao_leak"].values, [0.0] * 8 + [0.01] * 8)
    assert "xao_leak" in ds.attrs["cube_dims"] and len(ds.attrs["grids"]) == 2
    # old data untouched
    np.testing.assert_array_equal(ds["rho_star"].values[0], fake_record(plan.points[0].config)["rho_star"].values)


def test_cube_shape_and_values(tmp_path):
    plan = expand(["grid=paper60", "fidelity.duration_s=0.01"])
    st = Store.create(tmp_path / "p.zarr", plan, provenance())
    for i, p in enumerate(plan.points[:7]):
        st.write_run(i, fake_record(p.config), _meta(i))
    c = cube(open_store(tmp_path / "p.zarr"))
    assert c["rho_star"].dims == ("condition", "airmass", "rate_hz", "delay_frames", "fiber", "wavelength")
    assert c["rho_star"].shape == (5, 3, 2, 2, 7, 5)
    assert list(c["condition"].values) == ["p10", "p25", "p50", "p75", "p90"]
    # the zipped gain follows delay: a coordinate over the cube
    np.testing.assert_array_equal(c["gain"].sel(condition="p10", airmass=1.0, rate_hz=2000.0).values, [1.0, 0.4])
    p = plan.points[5]
    got = c["rho_star"].sel(condition=p.coords["condition"], airmass=p.coords["airmass"],
                            rate_hz=p.coords["rate_hz"], delay_frames=p.coords["delay_frames"]).values
    np.testing.assert_array_equal(got, fake_record(p.config)["rho_star"].values)
    assert (c["status"] == "ok").sum() == 7
    with pytest.raises(ValueError, match="not unique"):
        cube(open_store(tmp_path / "p.zarr"), dims=["condition"])


def test_interrupted_changes_of_structure_are_repaired(plan, tmp_path):
    path = tmp_path / "s.zarr"
    st = Store.create(path, plan, provenance())
    assert not list(tmp_path.glob("*.creating-*"))          # built aside, renamed into place
    st.write_run(0, fake_record(plan.points[0].config), _meta(0))
    # a writer killed during --extend: arrays along run grown, the run coordinate not
    for name, arr in st.arrays().items():
        if arr.metadata.dimension_names[0] == "run" and name != "run":
            arr.resize((12,) + tuple(arr.shape[1:]))
    # ... and during the growth of the time dimension: one array grown, the other not
    st.arrays()["wfe_nm_t"].resize((12, 30))
    st = Store.open(path)                                     # a writer's open repairs
    ds = open_store(path)
    assert ds.sizes["run"] == 8 and ds.sizes["time"] == 30
    assert ds["status"].values[0] == "ok" and list(ds["status"].values[1:]) == [""] * 7
    np.testing.assert_array_equal(ds["rho_star"].values[0], fake_record(plan.points[0].config)["rho_star"].values)


def test_float32_variables_roundtrip_with_nan_padding(plan, tmp_path):
    # a float32 record variable keeps its dtype and reopens (its NaN fill value is encoded as
    # xarray expects); the psf image of a record made float32 here
    path = tmp_path / "f32.zarr"
    st = Store.create(path, plan, provenance())
    r = fake_record(plan.points[0].config)
    r["psf_730"] = r["psf_730"].astype(np.float32)
    assert st.write_run(0, r, _meta(0)) == "ok"
    ds = open_store(path)
    assert ds["psf_730"].dtype == np.float32
    np.testing.assert_array_equal(ds["psf_730"].values[0], r["psf_730"].values)
    assert np.isnan(ds["psf_730"].values[1]).all()          # a run not written yet: NaN

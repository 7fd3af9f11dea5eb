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
from ristretto_grid.grid.testing import fake_meta as _meta
from ristretto_grid.grid.testing import fake_record


@pytest.fixture(scope="module")
def plan():
    # 2 conditions x 2 (delay, gain) x 2 rates: the fake record's time axis depends on the rate
    return expand(["grid=smoke", "xao.rate_hz=2000.0,4000.0"])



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


# --------------------------------------------------------------------------- format 2: shards, fixed-width strings, checksums
def _full_store(path, plan, run_chunk=None, n=None):
    st = Store.create(path, plan, provenance(), run_chunk=run_chunk)
    pts = plan.points[:n] if n else plan.points
    st.write_runs([(i, fake_record(p.config), _meta(i)) for i, p in enumerate(pts)])
    return st


def test_plain_xarray_opens_filters_and_groups_a_store(tmp_path):
    # only xarray + zarr, not open_store
    plan = expand(["grid=smoke", "seed=1,2"])
    path = tmp_path / "s.zarr"
    st = _full_store(path, plan)
    st.write_status(3, "")                       # one run not done
    recs = [fake_record(p.config) for p in plan.points]
    ds = xr.open_dataset(path, engine="zarr")
    assert ds["status"].dtype == object and ds["config_yaml"].dtype == object
    ok = ds.where(ds.status == "ok", drop=True)
    assert ok.sizes["run"] == 7 and set(ok.status.values) == {"ok"}
    means = ok.rho_star_mean.groupby("condition").mean()
    for cond in ("p10", "p90"):
        want = np.mean([float(r["rho_star_mean"]) for i, (p, r) in enumerate(zip(plan.points, recs))
                        if i != 3 and p.coords["condition"] == cond])
        assert float(means.sel(condition=cond)) == pytest.approx(want, rel=1e-12)
    # the record dimensions have their coordinates (one rate: all runs agree)
    for dim in ("time", "mode", "psf_y", "psf_x"):
        assert dim in ds.coords and ds[dim].dims == (dim,), dim
        np.testing.assert_array_equal(ds[dim].values, recs[0][dim].values)
    for name in ("condition", "seeing_arcsec", "gain", "seed", "fiber_angle_deg"):
        assert name in ds.coords, name
    # open_zarr (dask): filter with a computed condition, group, and the same numbers
    dz = xr.open_zarr(path)
    okz = dz.where((dz.status == "ok").compute(), drop=True)
    np.testing.assert_array_equal(okz.rho_star.values, ok.rho_star.values)
    assert okz.rho_star_mean.groupby("condition").mean().values == pytest.approx(means.values, rel=1e-12)


def test_differing_record_axes_become_a_sample_index_with_exact_per_run_values(plan, tmp_path):
    # two rates: the runs' time axes differ; time is the sample index, run_time exact
    path = tmp_path / "s.zarr"
    _full_store(path, plan)
    ds = xr.open_dataset(path, engine="zarr")
    n_t = ds.sizes["time"]
    np.testing.assert_array_equal(ds["time"].values, np.arange(n_t))
    assert "sample index" in ds["time"].attrs["long_name"] and ds["time"].attrs["units"] == "1"
    assert "run_time" in ds.coords
    for i, p in enumerate(plan.points):
        t = fake_record(p.config)["time"].values
        np.testing.assert_array_equal(ds["run_time"].values[i, : len(t)], t)
    np.testing.assert_array_equal(ds["mode"].values, np.arange(1, 51))     # mode still common


#: UDUNITS-2 unit strings (what CF tools accept) the store uses.
UDUNITS = {"1", "s", "m", "Hz", "arcsec", "m s-1", "degree", "nm", "rad", "ms"}


def test_cf_attributes_on_every_swept_coordinate(tmp_path):
    # CF units and long names
    plan = expand(["grid=smoke", "airmass=1.0,2.0", "xao.rate_hz=2000.0,4000.0", "xao.leak=0.0,0.01",
                   "condition.wind_mps=10.0,20.0"])
    path = tmp_path / "s.zarr"
    _full_store(path, plan, n=2)
    ds = xr.open_dataset(path, engine="zarr")
    want = {"seeing_arcsec": "arcsec", "airmass": "1", "rate_hz": "Hz", "gain": "1", "delay_frames": "1",
            "wind_mps": "m s-1", "duration_s": "s", "seed": "1", "xao_leak": "1"}
    for name, units in want.items():
        assert ds[name].attrs["units"] == units, name
        assert len(ds[name].attrs["long_name"]) > 5, name
    for name in ds.attrs["run_coords"]:
        assert ds[name].attrs.get("long_name"), name
        if ds[name].dtype.kind != "O":
            assert ds[name].attrs["units"] in UDUNITS, (name, ds[name].attrs["units"])
    for name in ("psf_y", "psf_x", "fiber_angle_deg", "wavelength", "time", "mode"):
        assert ds[name].attrs["units"] in UDUNITS, name
    assert "lambda/D" in ds["psf_y"].attrs["long_name"] and ds["psf_y"].attrs["units"] == "1"


def test_thread_pools_are_in_the_provenance(tmp_path):
    # BLAS/OpenMP thread pools of the creating client
    prov = provenance()
    blas = [p for p in prov["threadpools"] if p.get("user_api") == "blas"]
    assert blas and all(isinstance(p["num_threads"], int) and p["num_threads"] >= 1 for p in blas)
    assert all(p.get("internal_api") and p.get("version") for p in blas)
    plan = expand(["grid=smoke"])
    st = Store.create(tmp_path / "s.zarr", plan, prov)
    assert st.attrs["threadpools"] == json.loads(json.dumps(prov["threadpools"]))


def _shard(path, name):
    files = sorted(p for p in (path / name / "c").rglob("*") if p.is_file())
    assert len(files) == 1, files
    return files[0]


def test_damaged_runs_are_found_by_their_checksums(tmp_path, capsys):
    # overwrite 8 bytes of a chunk; delete a chunk
    import argparse

    from ristretto_grid.grid.commands import show_main, status_main

    plan = expand(["grid=smoke", "seed=1,2"])
    path = tmp_path / "s.zarr"
    _full_store(path, plan, run_chunk=2)
    assert Store.open(path, mode="r").verify().damaged == {}
    assert status_main(argparse.Namespace(store=str(path), verify=True)) == 0
    assert "8 done runs checked: 0 damaged" in capsys.readouterr().out
    # 8 bytes of the first chunk (runs 0 and 1) of rho_star_mean's shard: a CRC-32C error
    f = _shard(path, "rho_star_mean")
    with open(f, "r+b") as fh:
        fh.write(b"\xff" * 8)
    check = Store.open(path, mode="r").verify()
    assert sorted(check.damaged) == [0, 1] and "rho_star_mean" in check.damaged[0]
    assert status_main(argparse.Namespace(store=str(path), verify=True)) == 1
    out = capsys.readouterr().out
    assert "2 damaged" in out and plan.points[0].run_id in out
    # show refuses to print numbers it cannot trust, in one line
    assert show_main(argparse.Namespace(store=str(path), vs_fourier=False)) == 1
    err = capsys.readouterr().err
    assert "damaged" in err and "--verify" in err and len(err.strip().splitlines()) == 1
    # a deleted shard: its runs read as NaN, which their checksums catch
    _shard(path, "rho_star").unlink()
    check = Store.open(path, mode="r").verify()
    assert sorted(check.damaged) == list(range(8))
    assert "differ from their checksum" in check.damaged[5]
    # rewriting the damaged runs makes the store whole again
    st = Store.open(path)
    st.invalidate(check.damaged)
    assert st.statuses() == [""] * 8
    st.write_runs([(i, fake_record(p.config), _meta(i)) for i, p in enumerate(plan.points)])
    assert Store.open(path, mode="r").verify().damaged == {}
    ds = open_store(path)
    np.testing.assert_array_equal(ds["rho_star"].values[3], fake_record(plan.points[3].config)["rho_star"].values)


def test_a_failed_run_of_nan_and_a_grown_dimension_keep_their_checksums(plan, tmp_path):
    path = tmp_path / "s.zarr"
    st = Store.create(path, plan, provenance())
    wl = plan.points[0].config["piaan"]["wavelengths_m"]
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        failed = rrec.failed_record("failed", "boom", wl)
    st.write_runs([(0, failed, _meta(0))])
    # a longer record (rate 4000 Hz: 2x the time samples) grows time after run 0 and 1 exist
    short = [i for i, p in enumerate(plan.points) if p.config["xao"]["rate_hz"] == 2000.0]
    long_ = [i for i, p in enumerate(plan.points) if p.config["xao"]["rate_hz"] == 4000.0]
    st.write_runs([(short[1], fake_record(plan.points[short[1]].config), _meta(1))])
    st.write_runs([(long_[0], fake_record(plan.points[long_[0]].config), _meta(2))])
    check = Store.open(path, mode="r").verify()
    assert check.checked == 3 and check.damaged == {}


def test_batches_with_gaps_and_any_order(plan, tmp_path):
    path = tmp_path / "s.zarr"
    st = Store.create(path, plan, provenance())
    order = [5, 1, 2, 7]
    out = st.write_runs([(i, fake_record(plan.points[i].config), _meta(i)) for i in order])
    assert out == ["ok"] * 4
    ds = open_store(path)
    assert [s == "ok" for s in ds["status"].values] == [i in order for i in range(8)]
    for i in order:
        np.testing.assert_array_equal(ds["rho_star"].values[i], fake_record(plan.points[i].config)["rho_star"].values)
        assert ds["run_wall_s"].values[i] == 1.5 + i
    # a record the store cannot hold is stored failed with the reason, the batch goes on
    bad = fake_record(plan.points[0].config)
    bad["rho_star"] = bad["rho_star"].rename(fiber="fibre")
    st = Store.open(path)
    assert st.write_runs([(0, bad, _meta(0)), (3, fake_record(plan.points[3].config), _meta(3))]) == ["failed", "ok"]
    assert "could not store the record" in open_store(path)["reason"].values[0]


def test_long_strings_widen_their_array(plan, tmp_path):
    path = tmp_path / "s.zarr"
    st = Store.create(path, plan, provenance())
    width = st.arrays()["traceback"].dtype.itemsize
    tb = "Traceback (most recent call last):\n" + "  é ünïcode line\n" * 300
    st.write_runs([(0, fake_record(plan.points[0].config), {**_meta(0), "traceback": "short"})])
    st.write_runs([(1, fake_record(plan.points[1].config), {**_meta(1), "traceback": tb})])
    arr = Store.open(path, mode="r").arrays()["traceback"]
    assert arr.dtype.itemsize >= len(tb.encode()) > width
    ds = xr.open_dataset(path, engine="zarr")
    assert ds["traceback"].values[1] == tb and ds["traceback"].values[0] == "short"
    assert Store.open(path, mode="r").verify().damaged == {}
    assert not list(tmp_path.glob(".s.zarr.*"))


def test_a_writer_killed_while_widening_leaves_a_store_that_reopens(plan, tmp_path):
    import shutil

    path = tmp_path / "s.zarr"
    _full_store(path, plan)
    # killed between the two renames of a swap: the old array moved away, the new one built
    trash = tmp_path / ".s.zarr.trash-reason"
    side = tmp_path / ".s.zarr.widen-reason"
    shutil.copytree(path / "reason", side)
    (path / "reason").rename(trash)
    st = Store.open(path)
    assert "reason" in st.arrays() and not trash.exists() and not side.exists()
    assert st.verify().damaged == {}
    # killed while building the new array: the old one stands
    shutil.copytree(path / "reason", side)
    Store.open(path)
    assert not side.exists() and Store.open(path, mode="r").verify().damaged == {}


def test_file_count_grows_with_variables_not_runs(tmp_path):
    # 24 and 200 runs have the same files (one shard per variable)
    counts = {}
    for n in (24, 200):
        plan = expand(["grid=smoke", f"seed=range(1,{n // 4 + 1})"])
        path = tmp_path / f"s{n}.zarr"
        st = Store.create(path, plan, provenance())
        recs = [fake_record(p.config) for p in plan.points[:8]]
        for lo in range(0, n, 64):
            st.write_runs([(i, recs[i % 8], _meta(i)) for i in range(lo, min(n, lo + 64))])
        files = [p for p in path.rglob("*") if p.is_file()]
        n_arrays = len(Store.open(path, mode="r").arrays())
        counts[n] = len(files)
        assert len(files) <= 2 * n_arrays + 1
        assert Store.open(path, mode="r").verify().checked == n
    assert counts[24] == counts[200]


_KILLED_WRITER = r"""
import pickle, sys
from ristretto_grid.grid.store import Store
with open(sys.argv[2], "rb") as f:
    recs = pickle.load(f)
st = Store.open(sys.argv[1])
print("ready", flush=True)
first = True
while True:          # rewrite the same runs over and over, batch after batch, until killed
    for lo in range(0, len(recs), 5):
        st.write_runs([(i, recs[i], {"attempts": 1, "host": "h"}) for i in range(lo, min(len(recs), lo + 5))])
        if first:    # the test kills only once runs are stored, so the check has runs to check
            print("wrote", flush=True)
            first = False
"""


def test_sigkill_while_rewriting_shards_loses_no_stored_run(tmp_path):
    # shards are rewritten whole; a writer killed at any moment leaves every
    # stored run intact (each shard is replaced atomically, the status is written last)
    import os
    import signal
    import subprocess
    import sys
    import time

    plan = expand(["grid=smoke", "seed=range(1,17)"])
    path = tmp_path / "k.zarr"
    Store.create(path, plan, provenance(), run_chunk=8)
    want = {p.run_id: fake_record(p.config)["rho_star"].values for p in plan.points}
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(__import__("pathlib").Path(__file__).parents[1])]
                                                      + os.environ.get("PYTHONPATH", "").split(os.pathsep)))
    import pickle

    recs = tmp_path / "recs.pkl"
    recs.write_bytes(pickle.dumps([fake_record(p.config) for p in plan.points]))
    rng = np.random.default_rng(0)
    for k in range(2):
        proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(path), str(recs)], env=env,
                                stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "ready"
            assert proc.stdout.readline().strip() == "wrote"
            time.sleep(float(rng.uniform(0.0, 1.0)))        # then at a random moment of the rewrites
            proc.send_signal(signal.SIGKILL)
            proc.wait(30)
        finally:
            proc.kill()
        st = Store.open(path)            # as the next sweep does
        check = st.verify()
        assert check.damaged == {}, check.damaged
        ds = open_store(path)
        for i, rid in enumerate(ds["run"].values):
            if ds["status"].values[i] == "ok":
                np.testing.assert_array_equal(ds["rho_star"].values[i], want[rid])
    assert check.checked > 0
    assert not list(path.rglob("*.partial"))


def test_store_format_1_stays_readable_and_resumable(tmp_path):
    # a format-1 store (tests/data: vlen strings, one chunk per run) is readable, and a sweep can
    # still write into such a store
    import shutil
    from pathlib import Path

    base = Path(__file__).parent / "data" / "nightly_format1.zarr"   # the format-1 nightly baseline of 35bfc23
    ds = open_store(base)
    assert ds.sizes["run"] == 12 and set(ds["status"].values) <= {"ok", "diverged"}
    copy = tmp_path / "n.zarr"
    shutil.copytree(base, copy)
    st = Store.open(copy)
    assert st.format == 1 and st.verify().unverified == 12
    cfg = st.configs()[0]
    st.invalidate([0])
    assert st.write_runs([(0, fake_record(cfg), _meta(0))]) == ["ok"]
    ds = open_store(copy)
    assert ds["status"].values[0] == "ok"
    np.testing.assert_array_equal(ds["rho_star"].values[0], fake_record(cfg)["rho_star"].values)
    np.testing.assert_array_equal(ds["rho_star"].values[1:], open_store(base)["rho_star"].values[1:])


def test_a_format_1_store_migrates_to_format_2_with_the_same_values(tmp_path):
    from pathlib import Path

    from ristretto_grid.analysis.compare import compare_stores
    from ristretto_grid.grid.store import migrate

    base = Path(__file__).parent / "data" / "nightly_format1.zarr"   # the format-1 nightly baseline of 35bfc23
    out = migrate(base, tmp_path / "n2.zarr")
    st = Store.open(out, mode="r")
    assert st.format == 2 and st.verify().checked == 12 and st.verify().damaged == {}
    cmp = compare_stores(base, out, exact=True)
    assert not cmp.regressed and len(cmp.identical) == 12
    a, b = open_store(base), open_store(out)
    for name in a.variables:
        va, vb = np.asarray(a[name].values), np.asarray(b[name].values)
        if va.dtype.kind in "fc":
            np.testing.assert_array_equal(va, vb, err_msg=name)
        else:
            assert [str(x) for x in va.ravel()] == [str(x) for x in vb.ravel()], name
    raw = xr.open_dataset(out, engine="zarr")                  # plain xarray reads the migrated one
    assert raw.where(raw.status == "ok", drop=True).sizes["run"] == int((a.status == "ok").sum())

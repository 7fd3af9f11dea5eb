"""A damaged store with the default chunking (100 runs per chunk): a resume rewrites whole
shards from what is still readable and recomputes the runs that cannot be read; ``status``,
``show``, ``plot`` and ``status --verify`` report the damage in one line per damaged array
and run, and never raise (one line and exit 2 where the store cannot be read at all)."""
from __future__ import annotations

import errno
import warnings

import numpy as np
import pytest

from ristretto_grid import cli
from ristretto_grid import record as rrec
from ristretto_grid.config import ConfigError
from ristretto_grid.grid.expand import expand
from ristretto_grid.grid.provenance import provenance
from ristretto_grid.grid.store import RUN, RUN_CHUNK, Store, open_store
from ristretto_grid.grid.sweeper import Sweep
from ristretto_grid.grid.testing import fake_meta as _meta
from ristretto_grid.grid.testing import fake_record

RUNNER = "cluster.runner=ristretto_grid.grid.testing:fake_simulate"


@pytest.fixture(scope="module")
def plan():
    return expand(["grid=smoke", "seed=1,2"])



def _failed(plan):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return rrec.failed_record("failed", "boom", plan.points[0].config["piaan"]["wavelengths_m"])


def _store(path, plan, skip=(), failed=()):
    """A store of ``plan`` with the default chunking: every run written but ``skip``
    (not done), ``failed`` stored failed."""
    st = Store.create(path, plan, provenance())
    assert st.run_chunk == RUN_CHUNK and len(st) < RUN_CHUNK       # one chunk holds every run
    st.write_runs([(i, _failed(plan) if i in failed else fake_record(p.config), _meta(i))
                   for i, p in enumerate(plan.points) if i not in skip])
    return st


def _shard(path, name):
    files = sorted(p for p in (path / name / "c").rglob("*") if p.is_file())
    assert len(files) == 1, files
    return files[0]


def _overwrite(path, name, n=8):
    with open(_shard(path, name), "r+b") as fh:
        fh.write(b"\xff" * n)


def _run(argv, capsys):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _resume(path, plan):
    """What a sweep does on an existing store, without Dask: open (repair), write the
    planned arrays again, verify, invalidate the damaged runs, write the runs not done."""
    st = Store.open(path)
    st.restore_planned(plan)
    check = st.verify()
    st.invalidate(check.damaged)
    status = st.statuses()
    todo = [i for i, s in enumerate(status) if s not in rrec.STATUSES]
    st.write_runs([(i, fake_record(plan.points[i].config), _meta(i)) for i in todo])
    return check, todo


def _assert_values(path, plan, runs):
    ds = open_store(path)
    for i in runs:
        rec = fake_record(plan.points[i].config)
        for name in ("rho_star", "rho_star_mean", "strehl"):
            np.testing.assert_array_equal(ds[name].values[i], rec[name].values, err_msg=f"{name} of run {i}")


def test_a_resume_recomputes_the_runs_of_a_damaged_data_chunk(client, fake_dir, tmp_path, capsys):
    path = tmp_path / "s.zarr"
    ov = ["grid=smoke", "seed=1,2", RUNNER, f"store={path}"]
    assert Sweep(ov).run(client=client).stored == 8
    assert Store.open(path, mode="r").run_chunk == RUN_CHUNK
    _overwrite(path, "rho_star_mean")
    # status --verify: one line for the array, one per damaged run, exit 1
    rc, out, err = _run(["status", "--verify", path], capsys)
    assert rc == 1 and "Traceback" not in out + err
    assert [ln for ln in out.splitlines() if ln.startswith("damaged  ")] == [
        ln for ln in out.splitlines() if ln.startswith("damaged  rho_star_mean: unreadable chunk")]
    assert "8 damaged" in out and sum("unreadable chunk of rho_star_mean" in ln for ln in out.splitlines()) == 8
    # show: the table without the numbers it cannot read, the damage in one line on stderr
    rc, out, err = _run(["show", path], capsys)
    assert rc == 1 and "not done" in out and "damaged  rho_star_mean" in out
    assert len(err.strip().splitlines()) == 1 and "--verify" in err
    # the resume recomputes the 8 runs and rewrites the chunk; the store is whole again
    res = Sweep(ov).run(client=client)
    assert res.damaged == 8 and res.stored == 8
    check = Store.open(path, mode="r").verify()
    assert check.clean and check.checked == 8
    _assert_values(path, plan=expand(["grid=smoke", "seed=1,2"]), runs=range(8))
    again = Sweep(ov).run(client=client)
    assert again.stored == 0 and again.already_done == 8 and again.damaged == 0


def test_an_unreadable_status_chunk_keeps_the_statuses_the_checksums_prove(plan, tmp_path, capsys):
    path = tmp_path / "s.zarr"
    _store(path, plan, skip=(7,), failed=(3,))
    want = Store.open(path, mode="r").statuses()
    assert want[3] == "failed" and want[7] == "" and want.count("ok") == 6
    _overwrite(path, "status")
    st = Store.open(path, mode="r")
    assert st._read_rows(st.arrays()["status"])[1].all()      # the chunk cannot be read
    assert st.statuses() == want                              # ... but every status is proven
    check = st.verify()
    assert check.damaged == {} and check.unreadable == {"status": list(range(8))} and len(check.recovered) == 7
    rc, out, err = _run(["status", "--verify", path], capsys)
    assert rc == 1 and "Traceback" not in out + err
    assert "7/8 done" in out and sum(ln.startswith("damaged  status:") for ln in out.splitlines()) == 1
    rc, out, err = _run(["status", path], capsys)
    assert rc == 0 and "damaged  status:" in out and "Traceback" not in err
    rc, out, err = _run(["show", path], capsys)
    assert rc == 1 and "FAILED: boom" in out and len(err.strip().splitlines()) == 1
    # a writer's open (what a sweep does first) writes the chunk again: nothing recomputed
    check, todo = _resume(path, plan)
    assert check.clean and todo == [7]
    st = Store.open(path, mode="r")
    assert not st._read_rows(st.arrays()["status"])[1].any()
    assert st.statuses()[:7] == want[:7] and st.statuses()[7] == "ok" and st.verify().clean


def test_a_status_no_checksum_proves_is_not_done(plan, tmp_path):
    # runs whose data chunk is unreadable too: their status cannot be proven
    path = tmp_path / "s.zarr"
    _store(path, plan)
    _overwrite(path, "status")
    _overwrite(path, "rho_star_mean")
    st = Store.open(path, mode="r")
    assert st.statuses() == [""] * 8
    check = st.verify()
    assert sorted(check.damaged) == list(range(8)) and "status" in check.damaged[0]
    check, todo = _resume(path, plan)
    assert todo == list(range(8))
    assert Store.open(path, mode="r").verify().clean
    _assert_values(path, plan, range(8))


@pytest.mark.parametrize("how", ["truncate", "delete"])
def test_a_truncated_or_deleted_shard_is_rewritten_by_a_resume(how, plan, tmp_path, capsys):
    path = tmp_path / "s.zarr"
    _store(path, plan, skip=(6, 7))             # two runs not done yet: the resume writes them too
    f = _shard(path, "rho_star")
    if how == "truncate":
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    else:
        f.unlink()
    check = Store.open(path, mode="r").verify()
    assert sorted(check.damaged) == list(range(6))
    assert (check.unreadable == {"rho_star": list(range(8))}) == (how == "truncate")
    rc, out, err = _run(["status", "--verify", path], capsys)
    assert rc == 1 and "6 damaged" in out and "Traceback" not in err
    for command in ("show", "status"):
        rc, out, err = _run([command, path], capsys)
        assert "Traceback" not in out + err
    check, todo = _resume(path, plan)
    assert todo == list(range(8))
    assert Store.open(path, mode="r").verify().clean
    _assert_values(path, plan, range(8))


def test_a_resume_keeps_what_is_readable_of_a_rewritten_shard(plan, tmp_path):
    # a damaged chunk of a bookkeeping array: only the runs it holds are recomputed, and
    # writing some runs into the shard keeps the others' readable values
    path = tmp_path / "s.zarr"
    _store(path, plan, skip=(5,))
    _overwrite(path, "attempts")
    st = Store.open(path)
    st.write_runs([(5, fake_record(plan.points[5].config), _meta(5))])     # through the damaged chunk
    st = Store.open(path, mode="r")
    assert not st._read_rows(st.arrays()["attempts"])[1].any()
    assert st.statuses() == ["ok"] * 8
    check = st.verify()
    assert sorted(check.damaged) == [0, 1, 2, 3, 4, 6, 7]          # their attempts are lost: recomputed
    _assert_values(path, plan, range(8))                           # the other arrays untouched


def test_unreadable_planned_arrays_are_written_again_from_the_plan(plan, tmp_path, capsys):
    # run coordinates, label, config: written when the runs are planned, not by a resume
    path = tmp_path / "s.zarr"
    _store(path, plan)
    want = open_store(path)
    for name in ("condition", "seeing_arcsec", "label", "config_yaml"):
        _overwrite(path, name)
    check = Store.open(path, mode="r").verify()
    assert sorted(check.unreadable) == ["condition", "config_yaml", "label", "seeing_arcsec"]
    assert check.damaged == {}                  # the runs' own values are intact
    rc, out, err = _run(["status", path], capsys)
    assert rc == 0 and sum(ln.startswith("damaged  ") for ln in out.splitlines()) == 3   # status reads 3 of them
    rc, out, err = _run(["status", "--verify", path], capsys)
    assert rc == 1 and sum(ln.startswith("damaged  ") for ln in out.splitlines()) == 4 and "Traceback" not in err
    st = Store.open(path)
    assert st.restore_planned(plan) == ["label", "config_yaml", "condition", "seeing_arcsec"]
    assert Store.open(path, mode="r").verify().clean
    got = open_store(path)
    for name in ("condition", "seeing_arcsec", "label", "config_yaml", "status"):
        assert list(got[name].values) == list(want[name].values), name


def test_unreadable_run_identities_come_from_the_runs_configs(plan, tmp_path, capsys):
    path = tmp_path / "s.zarr"
    _store(path, plan)
    _overwrite(path, "run")
    assert Store.open(path, mode="r").run_ids == [p.run_id for p in plan.points]
    rc, out, err = _run(["status", "--verify", path], capsys)
    assert rc == 1 and "0 damaged" in out and "damaged  run: " in out and "Traceback" not in err
    rc, out, err = _run(["show", path], capsys)
    assert rc == 1 and "8/8 done" not in out and "2/2" in out       # every point computed, shown
    st = Store.open(path)                                            # a writer's open writes them again
    assert not st._read_rows(st.arrays()[RUN])[1].any() and st.verify().clean
    assert list(open_store(path)[RUN].values) == [p.run_id for p in plan.points]


def test_no_side_copy_of_a_rewrite_is_left(plan, tmp_path):
    path = tmp_path / "s.zarr"
    _store(path, plan, skip=(0,))
    _overwrite(path, "rho_star")
    side = tmp_path / ".s.zarr.rewrite-rho_star"
    side.mkdir()                                  # as a writer killed during a rewrite leaves it
    st = Store.open(path)
    assert not side.exists()
    st.write_runs([(0, fake_record(plan.points[0].config), _meta(0))])
    assert not any(p.name.startswith(".s.zarr.") for p in tmp_path.iterdir())


def test_a_store_that_cannot_be_read_at_all_is_one_line_and_exit_2(plan, tmp_path, capsys):
    path = tmp_path / "s.zarr"
    _store(path, plan)
    ids = tmp_path / "ids.zarr"
    _store(ids, plan)
    _overwrite(ids, "run")                        # the run identities, and the configs they hash
    _overwrite(ids, "config_yaml")
    (path / "zarr.json").write_text("{garbled")   # the root metadata
    for store in (path, ids):
        for argv in (["status", store], ["status", "--verify", store], ["show", store],
                     ["plot", store, "--no-fourier", "--out", tmp_path / "figs"]):
            rc, out, err = _run(argv, capsys)
            assert rc == 2 and out == "" and err.count("\n") == 1 and "Traceback" not in err, (argv, err)
            assert str(store) in err
    with pytest.raises(ConfigError, match="identities"):     # a sweep: one line (ConfigError), exit 2
        Store.open(ids)


def test_plot_of_a_damaged_store_leaves_out_the_runs_it_cannot_read(plan, tmp_path, capsys):
    path = tmp_path / "s.zarr"
    _store(path, plan)
    _overwrite(path, "rho_star_mean")
    rc, out, err = _run(["plot", path, "--no-fourier", "--out", tmp_path / "figs"], capsys)
    assert rc == 1 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "damaged  rho_star_mean" in out and any((tmp_path / "figs").glob("*.png"))


def test_plot_says_in_one_line_why_it_cannot_write_its_figures(plan, tmp_path, capsys, monkeypatch):
    path = tmp_path / "s.zarr"
    _store(path, plan)
    rc, out, err = _run(["plot", path, "--no-fourier", "--out", "/proc/ristretto-figures"], capsys)
    assert rc == 2 and err.count("\n") == 1 and "cannot write the figures" in err and "--out" in err
    # a file system that goes read-only while the figures are written
    from ristretto_grid.analysis import figures

    def readonly(*a, **k):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(figures, "make_figures", readonly)
    rc, out, err = _run(["plot", path, "--no-fourier"], capsys)
    assert rc == 2 and err.count("\n") == 1 and "Read-only file system" in err and "Traceback" not in err

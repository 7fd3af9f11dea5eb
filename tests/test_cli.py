"""The command line as a Hydra / xarray user meets it: complete config errors, one-line
path errors checked before any work, --version / --cfg / help texts, output for every accepted
configuration, validation before work, compare's number formatting. No Dask here (see
test_grid_sweep.py for the sweep's progress lines, dashboard, Ctrl-C and --retry-failed)."""
from __future__ import annotations

import errno
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from ristretto_grid import cli
from ristretto_grid.config import ConfigError, compose, run_id, to_plain
from ristretto_grid.grid import paths

ROOT = Path(__file__).resolve().parents[1]


def _run(argv, capsys):
    rc = cli.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def _no_work(monkeypatch):
    """Make any simulation, sweep cluster or Fourier evaluation fail the test."""
    import ristretto_grid.simulate as sim
    from ristretto_grid.grid import executor

    def boom(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr(sim, "simulate", boom)
    monkeypatch.setattr(executor.Executor, "__enter__", boom)


# --------------------------------------------------------------------------- config errors
def test_a_missing_group_option_lists_every_option_and_suggests_one():
    with pytest.raises(ConfigError) as e:
        compose(["condition=p99"])
    msg = str(e.value)
    assert all(p in msg for p in ("p10", "p25", "p50", "p75", "p90")), msg
    assert "_schema" not in msg and "did you mean p90?" in msg
    with pytest.raises(ConfigError) as e:
        compose(["grid=smok"])
    grids = sorted(p.stem for p in (Path(__file__).resolve().parents[1] / "conf" / "grid").glob("*.yaml"))
    assert ", ".join(grids) in str(e.value) and "did you mean smoke?" in str(e.value)


def test_a_bad_value_keeps_its_cause_and_a_misspelled_key_gets_the_closest_one():
    with pytest.raises(ConfigError) as e:
        compose(["xao.gain=abc"])
    assert "could not be converted to Float" in str(e.value) and "xao.gain" in str(e.value)
    for bad in ("xao.gian=1", "+xao.gian=1"):      # the schema is closed: '+' does not add a key
        with pytest.raises(ConfigError) as e:
            compose([bad])
        assert "unknown key xao.gian (did you mean xao.gain?)" in str(e.value)
        assert "+xao.gian" not in str(e.value)
    with pytest.raises(ConfigError) as e:
        compose(["xao.rwfs.sidse=3"])
    assert "did you mean xao.rwfs.sides?" in str(e.value)


# --------------------------------------------------------------------------- paths and output
@pytest.mark.parametrize("command", ["show", "status", "plot", "bless"])
def test_a_missing_store_is_one_line_and_exit_2(command, capsys, tmp_path):
    rc, out, err = _run([command, str(tmp_path / "nonexistent.zarr")], capsys)
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and "nonexistent.zarr" in err and "Traceback" not in err


def test_a_garbled_root_metadata_is_named(capsys, tmp_path, smoke_store):
    bad = tmp_path / "bad.zarr"
    bad.mkdir()
    (bad / "zarr.json").write_text("{not json")
    for argv in (["status", str(bad)], ["compare", str(bad), str(smoke_store)], ["show", str(bad)]):
        rc, _, err = _run(argv, capsys)
        assert rc == 2 and f"{bad / 'zarr.json'} is not valid JSON" in err and err.count("\n") == 1


def test_status_into_a_closed_pipe_is_not_an_error(smoke_store):
    # `ristretto-grid status STORE | head`: the reader is gone before we write
    proc = subprocess.Popen([sys.executable, "-m", "ristretto_grid.cli", "status", str(smoke_store)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(120) == 0 and "BrokenPipeError" not in err and "Traceback" not in err, err


def test_simulate_out_with_a_bad_suffix_fails_before_running(capsys, monkeypatch, tmp_path):
    _no_work(monkeypatch)
    rc, _, err = _run(["simulate", "--out", str(tmp_path / "run.txt")], capsys)
    assert rc == 2 and "use a .zarr or .nc suffix" in err
    rc, _, err = _run(["simulate", "--out", str(tmp_path / "no" / "such" / "run.nc")], capsys)
    assert rc == 2 and "does not exist" in err


def test_simulate_out_refuses_a_store_or_a_file_before_running(capsys, monkeypatch, tmp_path, smoke_store):
    _no_work(monkeypatch)
    before = sorted(p.name for p in Path(smoke_store).iterdir())
    for force in ([], ["--force"]):                # a results store: never, even with --force
        rc, _, err = _run(["simulate", "--out", str(smoke_store), *force], capsys)
        assert rc == 2 and "is a results store (Zarr)" in err and len(err.strip().splitlines()) == 1, err
    assert sorted(p.name for p in Path(smoke_store).iterdir()) == before
    folder = tmp_path / "plain.zarr"
    folder.mkdir()
    rc, _, err = _run(["simulate", "--out", str(folder), "--force"], capsys)
    assert rc == 2 and "is an existing folder" in err
    f = tmp_path / "run.nc"
    f.write_text("keep")
    rc, _, err = _run(["simulate", "--out", str(f)], capsys)
    assert rc == 2 and "the file exists; --force overwrites it" in err and f.read_text() == "keep"


def test_simulate_out_where_nothing_can_be_created_fails_before_running(capsys, monkeypatch, tmp_path):
    _no_work(monkeypatch)
    rc, _, err = _run(["simulate", "--out", "/proc/x.zarr"], capsys)
    assert rc == 2 and "cannot write in /proc" in err and "Traceback" not in err
    assert not list(tmp_path.iterdir())


def test_simulate_out_force_replaces_a_file_and_then_refuses_the_store_it_wrote(capsys, monkeypatch, tmp_path):
    import ristretto_grid.simulate as sim
    from ristretto_grid.grid.testing import fake_simulate
    monkeypatch.setattr(sim, "simulate", lambda cfg, progress=None: fake_simulate(to_plain(cfg)))
    out = tmp_path / "run.zarr"
    out.write_text("an old file")
    rc, stdout, err = _run(["simulate", "--no-progress", "--force", "--out", str(out)], capsys)
    assert rc == 0 and f"saved {out}" in stdout, err
    assert (out / "zarr.json").is_file() and [p.name for p in tmp_path.iterdir()] == ["run.zarr"]
    rc, _, err = _run(["simulate", "--no-progress", "--force", "--out", str(out)], capsys)
    assert rc == 2 and "is a results store (Zarr)" in err


def test_simulate_out_a_failed_save_is_one_line_and_leaves_nothing(capsys, monkeypatch, tmp_path):
    import ristretto_grid.simulate as sim
    from ristretto_grid.grid.testing import fake_simulate
    monkeypatch.setattr(sim, "simulate", lambda cfg, progress=None: fake_simulate(to_plain(cfg)))

    def full(ds, path):
        Path(path).mkdir()
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(sim, "save_record", full)
    rc, _, err = _run(["simulate", "--no-progress", "--out", str(tmp_path / "run.zarr")], capsys)
    assert rc == 2 and "could not be saved" in err and "No space left" in err and "Traceback" not in err
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("overrides", [["xao.bwfs.enabled=false"], ["piaan.enabled=false"],
                                       ["xao.rwfs.type=zernike"], ["noise.enabled=false"]])
def test_fourier_text_output_works_for_configurations_validate_accepts(overrides, capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("RISTRETTO_CACHE", str(tmp_path / "cache"))
    rc, out, err = _run(["fourier", *overrides], capsys)
    assert rc == 0, err
    assert "noise gain R-WFS" in out and "Traceback" not in err
    if overrides == ["xao.bwfs.enabled=false"]:
        assert "B-WFS -;" in out          # no B-WFS: a dash, not a TypeError


# --------------------------------------------------------------------------- sweep hint, --version, --cfg, help
def test_a_comma_value_in_simulate_points_to_sweep(capsys, monkeypatch):
    _no_work(monkeypatch)
    rc, _, err = _run(["simulate", "seed=1,2"], capsys)
    assert rc == 2 and "ristretto-grid sweep seed=1,2" in err and "--multirun" not in err


def test_version_and_cfg_print_without_running(capsys, monkeypatch):
    _no_work(monkeypatch)
    rc, out, _ = _run(["--version"], capsys)
    assert rc == 0 and out.startswith("ristretto-grid ") and "(code " in out
    for command in ("simulate", "bench", "fourier"):
        rc, out, _ = _run([command, "--cfg", "seed=3", "condition=p90"], capsys)
        assert rc == 0
        body, ident = out.rsplit("# run_id ", 1)
        plain = yaml.safe_load(body)
        assert plain["seed"] == 3 and plain["condition"]["name"] == "p90"
        assert ident.split()[0] == run_id(to_plain(compose(["seed=3", "condition=p90"])))


def test_sweep_cfg_prints_the_plan_without_running(capsys, monkeypatch, tmp_path):
    _no_work(monkeypatch)
    rc, out, _ = _run(["sweep", "grid=smoke", f"store={tmp_path / 's.zarr'}", "--cfg"], capsys)
    assert rc == 0 and "grid     smoke: 4 runs" in out and out.count("condition=p") == 4
    assert not (tmp_path / "s.zarr").exists()


def test_every_option_of_every_command_has_a_help_text():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    missing = [f"{name} {a.dest}" for name, sp in sub.choices.items() for a in sp._actions
               if not a.help and a.dest != "help"]
    assert missing == []


# --------------------------------------------------------------------------- validation before work
def test_a_negative_seed_fails_before_any_work(capsys, monkeypatch, tmp_path):
    _no_work(monkeypatch)
    for argv in (["simulate", "seed=-1"], ["sweep", "grid=smoke", "seed=-1", f"store={tmp_path / 's.zarr'}"]):
        rc, _, err = _run(argv, capsys)
        assert rc == 2 and "seed=-1: must be an integer >= 0" in err, err
    assert not (tmp_path / "s.zarr").exists()


def test_unusable_store_paths_are_one_line_before_the_cluster_starts(capsys, monkeypatch, tmp_path):
    _no_work(monkeypatch)
    afile = tmp_path / "afile.zarr"
    afile.write_text("x")
    garbled = tmp_path / "garbled.zarr"
    garbled.mkdir()
    (garbled / "zarr.json").write_text("{")
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    cases = {"/proc/forbidden.zarr": "cannot write in /proc",
             str(afile): "is a regular file",
             str(garbled): "zarr.json is not valid JSON",
             str(other): "not a results store"}
    for store, says in cases.items():
        rc, _, err = _run(["sweep", "grid=smoke", f"store={store}"], capsys)
        assert rc == 2 and says in err and err.count("\n") == 1, (store, err)


def test_a_read_only_file_system_is_reported_before_work(monkeypatch, tmp_path):
    def erofs(directory):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(paths, "_probe", erofs)
    with pytest.raises(paths.StorePathError, match=r"cannot write in .* \(read-only file system\)"):
        paths.check_writable(tmp_path / "new.zarr")


# --------------------------------------------------------------------------- compare's numbers
def test_extreme_relative_changes_are_formatted_sanely():
    from ristretto_grid.analysis.results import _nse, _pct

    assert _pct(0.1234) == "+12.34 %" and _pct(-0.5) == "-50.00 %"
    assert _pct(-1.84e234) == "-1.84e+236 %"
    assert len(_pct(1e300)) < 16 and _nse(3.21) == "3.2" and _nse(1e230) == "1.00e+230"


# --------------------------------------------------------------------------- progress in a batch log
def test_simulate_progress_lines_for_a_log():
    import time

    lines = []
    with cli.BatchProgress(every_s=0.05, write=lines.append) as bp:
        time.sleep(0.3)                       # building the instrument: no frame yet
        bp(50, 200)
        time.sleep(0.3)
    assert any(ln.startswith("simulate: building the instrument") for ln in lines), lines
    assert any(ln.startswith("simulate: frame 50/200 (25 %)") and "ETA" in ln for ln in lines), lines

"""The design search (``ristretto-grid search``) on the fake runner with a known optimum.

The runs are ``ristretto_grid.grid.testing:fake_optimum`` (a bowl around FAKE_OPTIMUM), so the
machinery is tested, not physics: search spaces and their errors, the optimum found within a
stated tolerance in a stated number of trials, SIGKILL of the client and resume, the stages
written to the results store with their coordinates, and the report.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ristretto_grid import cli
from ristretto_grid.grid import testing as gtest

RUNNER = "cluster.runner=ristretto_grid.grid.testing:fake_optimum"
BASE = """
params:
  xao.gain: interval(0.1, 1.5)
  xao.bwfs.phase_shift_rad: interval(0.3, 2.0)
  xao.delay_frames: choice(1, 2)
overrides: [duration_s=0.02]
conditions: {p10: 0.25, p50: 0.5, p90: 0.25}
stage1: {trials: 8, runner: "ristretto_grid.grid.testing:fake_optimum"}
stage2: {top_k: 3, seeds: [1, 2, 3], fidelity: quick}
stage3: {top: 1, seeds: [1, 2, 3], fidelity: paper}
"""


def _space(tmp_path: Path, text: str, name: str = "s") -> str:
    p = tmp_path / f"{name}.yaml"
    p.write_text(text)
    return f"search={p}"


def _cli_error(capsys, argv) -> str:
    rc = cli.main(["search", *argv, "--cfg"])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize("params, key, why", [
    ("xao.gian: interval(0.2, 1.0)", "xao.gian", "unknown config key"),
    ("xao.gain: interval(1.0, 0.2)", "xao.gain", "empty"),
    ("xao.delay_frames: range(3, 1)", "xao.delay_frames", "empty"),
    ("xao.rate_hz: choice(fast, 2000)", "xao.rate_hz", "wrong type"),
    ("xao.bwfs.type: interval(0, 1)", "xao.bwfs.type", "numeric"),
    ("xao.gain_mode: choice(fixed, 3)", "xao.gain_mode", "wrong type"),
    ("xao.gain: interval(-1.0, 0.5)", "xao.gain", "refused"),
    ("xao: choice(goal, nosuch)", "xao", "no option"),
    ("xao.gain: 0.5", "xao.gain", "not a range"),
])
def test_bad_search_spaces_exit_2_with_one_line_naming_the_key(tmp_path, capsys, params, key, why):
    err = _cli_error(capsys, [_space(tmp_path, f"params:\n  {params}\n")])
    assert f" {key}:" in err and why in err, err


def test_bad_search_overrides_and_settings_exit_2_naming_the_key(tmp_path, capsys):
    sp = _space(tmp_path, BASE)
    assert "xao.gain" in _cli_error(capsys, [sp, "xao.gain=interval(0.9, 0.3)"])
    assert "stage1.trals" in _cli_error(capsys, [sp, "search.stage1.trals=5"])
    assert "stage2.seeds" in _cli_error(capsys, [sp, "search.stage2.seeds=[1,2]"])
    assert "conditions.p55" in _cli_error(capsys, [sp, "search.conditions={p55: 1.0}"])
    assert "search=nosuch" in _cli_error(capsys, ["search=nosuch"])
    # a good one: --cfg prints the axes, the command-line range replacing the file's
    assert cli.main(["search", sp, "xao.gain=interval(0.3, 0.9)", "xao.delay_frames=1", "--cfg"]) == 0
    out = capsys.readouterr().out
    assert "interval(0.3, 0.9)" in out and "xao.delay_frames=1" in out


def test_the_shipped_search_spaces_validate():
    from ristretto_grid.search.space import available, load

    names = available()
    assert {"xao", "fake", "fusion", "design"} <= set(names)
    for n in names:
        spec = load([f"search={n}"])
        assert spec.params


def test_an_optional_numeric_key_takes_an_interval():
    """xao.flux_split is Optional[float] (null by default): a numeric range, not a refusal."""
    from ristretto_grid.search.space import load

    spec = load(["search=fusion"])
    p = {q.key: q for q in spec.params}["xao.flux_split"]
    assert p.kind == "float" and (p.low, p.high) == (0.2, 0.9)


def test_a_list_valued_choice_is_held_as_override_text():
    """Optuna stores only scalar choices: a list (the R-WFS band) is held as its override text
    and turned back into the same override."""
    from ristretto_grid.grid.expand import parse_overrides
    from ristretto_grid.search.space import load

    spec = load(["search=fusion"])
    p = {q.key: q for q in spec.params}["xao.rwfs_band_m"]
    assert all(isinstance(c, str) for c in p.choices)
    ov = parse_overrides([p.override(p.choices[0])])[0]
    assert list(ov.value()) == [1.2e-6, 2.0e-7]


def test_search_finds_the_known_optimum(client, tmp_path):
    """TPE (sampler seed 0, trials one at a time: reproducible), 40 stage-1 trials: the best design
    is within 0.07 of the optimum gain, 0.15 rad of its phase shift, at delay 1, and its rho_star
    within 10 % of the optimum's (seed 0 first gets there at trial 10; other seeds:
    docs/findings/search.md)."""
    from ristretto_grid.search.study import Search, feasible_trials, open_storage, open_study, ranked

    se = Search([_space(tmp_path, BASE), RUNNER, f"store={tmp_path / 'opt.zarr'}", "search.stage1.trials=40",
                 "search.stage1.parallel=1", "search.seed=0"])
    (r1,) = se.run(client=client, stages=(1,))
    assert r1.trials == 40
    best = ranked(feasible_trials(open_study(se.spec, open_storage(se.journal), 1)))[0]
    opt = gtest.FAKE_OPTIMUM
    assert abs(best.params["xao.gain"] - opt["xao.gain"]) <= 0.07, best.params
    assert abs(best.params["xao.bwfs.phase_shift_rad"] - opt["xao.bwfs.phase_shift_rad"]) <= 0.15, best.params
    assert best.params["xao.delay_frames"] == 1
    # the optimum's objective: the weighted log10 of rho_star at seeing s: 1e-5 (s / 0.5)^2
    from ristretto_grid.config import compose

    w = se.spec.conditions
    seeing = {c: float(compose([f"condition={c}"]).condition.seeing_arcsec) for c in w}
    v_opt = sum(wc * math.log10(gtest.FAKE_OPTIMUM_RHO * (seeing[c] / 0.5) ** 2) for c, wc in w.items()) / sum(w.values())
    assert best.values[0] - v_opt <= math.log10(1.10), (best.values[0], v_opt)


def test_sigkill_of_the_client_mid_search_resumes_with_the_same_trials_none_computed_twice(join_client, tmp_path):
    import optuna

    from ristretto_grid.search.study import open_storage

    store = tmp_path / "k.zarr"
    argv = [sys.executable, "-m", "ristretto_grid.cli", "search", _space(tmp_path, BASE, "k"), RUNNER,
            f"store={store}", "search.stage1.trials=14", *join_client(), "--stages", "1"]
    fake = tmp_path / "fake"
    env = dict(os.environ, RISTRETTO_FAKE_DIR=str(fake), RISTRETTO_FAKE_SLEEP_S="0.2")
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.time()
        while len(gtest.markers(fake)) < 15:   # 5 trials of 3 conditions
            assert proc.poll() is None and time.time() - t0 < 120, "the search ended before it was killed"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        proc.kill()
    journal = tmp_path / "k.optuna.log"
    st = optuna.load_study(study_name="k/stage1", storage=open_storage(journal))
    before = {t.number: (t.state, dict(t.params)) for t in st.trials}
    n_done = sum(s == optuna.trial.TrialState.COMPLETE for s, _ in before.values())
    assert 3 <= n_done < 14, before
    time.sleep(2.0)            # the tasks the killed client left on the cluster finish meanwhile
    out = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    st = optuna.load_study(study_name="k/stage1", storage=open_storage(journal))
    after = {t.number: t for t in st.trials}
    assert sorted(after) == list(range(14))                     # no trial lost, none added twice
    for t in after.values():      # every trial finished: complete, or failed for a diverged run (gain >= 1.2)
        assert t.state == optuna.trial.TrialState.COMPLETE or (
            t.state == optuna.trial.TrialState.FAIL and t.user_attrs["n_failed"] > 0), (t.number, t.state, t.params)
    for n, (state, params) in before.items():                   # the same trials: same parameters
        if state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.RUNNING):
            assert after[n].params == params
    calls = gtest.markers(fake)
    assert len(calls) == 14 * 3                                  # every run of every trial ...
    assert set(calls.values()) == {1}, {k: v for k, v in calls.items() if v > 1}   # ... computed once


def test_stages_write_runs_with_trial_and_stage_coordinates_and_report(client, tmp_path, capsys):
    from ristretto_grid.grid import cube, open_store
    from ristretto_grid.grid.commands import results_table
    from ristretto_grid.search.report import write_report
    from ristretto_grid.search.study import Search

    sp = _space(tmp_path, BASE, "m")
    store = tmp_path / "m.zarr"
    se = Search([sp, RUNNER, f"store={store}", "search.stage1.trials=10", "search.stage2.conditions=[p50]",
                 "search.stage3.conditions=[p50, p90]", "search.stage2.diverse=false"])
    r1, r2, r3 = se.run(client=client)
    assert (r1.trials, r2.trials, r3.trials) == (10, 3, 1)
    assert r2.computed == 3 * 1 * 3 and r3.computed == 1 * 2 * 3     # designs x conditions x seeds
    assert r2.spearman is not None and r2.spearman >= 0.99      # the fake: 1 % seed noise only
    ds = open_store(store)
    assert sorted(set(ds["search_stage"].values.tolist())) == [2, 3]
    c = cube(ds)
    assert list(c.dims)[:4] == ["search_stage", "search_trial", "condition", "seed"]
    assert "search_trial" in results_table(ds)
    # stage 3 ran the best stage-2 design at paper fidelity
    best2 = min(r2.designs, key=lambda d: d["values"][0])
    assert r3.designs[0]["stage1_trial"] == best2["stage1_trial"]
    assert set(ds["fidelity"].values[ds["search_stage"].values == 3]) == {"paper"}
    # diverse (the default): the top k hold one design per combination of the choice() params
    from ristretto_grid.search.study import open_storage

    div = Search([sp, RUNNER, f"store={store}"]).candidates(open_storage(se.journal), 2)
    assert sorted(d[1]["xao.delay_frames"] for d in div) == [1, 2]
    # a rerun computes nothing (stage 1 complete, stages 2 and 3 stored)
    again = se.run(client=client)
    assert [r.computed for r in again] == [0, 0, 0]
    s = write_report(se.spec, se.journal, tmp_path / "rep")
    for f in ("report.md", "report.json", "pareto.png", "importances.png", "convergence.png"):
        assert (tmp_path / "rep" / f).stat().st_size > 0
    pc = s["best_per_condition"]
    assert pc["p50"]["stage"] == 3 and pc["p50"]["rho_star_mean_se"] > 0 and len(pc["p50"]["seeds"]) == 3
    assert pc["p10"]["stage"] == 1            # p10 ran in stage 1 only
    assert cli.main(["search", sp, RUNNER, f"store={store}", "--report-only",
                     "--report", str(tmp_path / "rep2")]) == 0
    assert (tmp_path / "rep2" / "report.md").is_file()
    capsys.readouterr()
    assert cli.main(["search", sp, f"store={tmp_path / 'none.zarr'}", "--report-only"]) == 2


def test_several_objectives_use_nsga2_and_cmaes_refuses_choices(tmp_path, capsys):
    import optuna

    from ristretto_grid.search.space import load
    from ristretto_grid.search.study import make_sampler

    sp = _space(tmp_path, BASE)
    assert isinstance(make_sampler(load([sp, "search.objectives=[rho_star,rate_hz]"])), optuna.samplers.NSGAIISampler)
    assert isinstance(make_sampler(load([sp])), optuna.samplers.TPESampler)
    assert isinstance(make_sampler(load([sp, "search.sampler=cmaes", "xao.delay_frames=1"])),
                      optuna.samplers.CmaEsSampler)
    assert "xao.delay_frames" in _cli_error(capsys, [sp, "search.sampler=cmaes"])


def test_the_report_lists_an_infeasible_design_and_its_conditions(tmp_path):
    """A stage-3 design that diverges at one condition is shown (not dropped): the stage table
    marks it infeasible with the count of runs, the diverged condition says so, and the best
    design per condition still takes its values where all its runs were ok."""
    import optuna

    from ristretto_grid.search import report
    from ristretto_grid.search.space import load
    from ristretto_grid.search.study import open_storage, open_study

    spec = load([_space(tmp_path, BASE)])
    storage = open_storage(tmp_path / "s.optuna.log")
    st = open_study(spec, storage, 3)
    ok = {"n": 3, "n_ok": 3, "seeds": [1, 2, 3], "rho_star_mean": 4.0e-5, "rho_star_mean_se": 2.0e-6}
    bad = {"n": 3, "n_ok": 0, "seeds": [1, 2, 3], "rho_star_mean": None, "rho_star_mean_se": None}
    params = {"xao.gain": 0.6, "xao.bwfs.phase_shift_rad": 1.1, "xao.delay_frames": 1}
    st.add_trial(optuna.trial.create_trial(
        params=params, distributions={k: spec.distributions()[k] for k in params}, values=None,
        state=optuna.trial.TrialState.FAIL,
        user_attrs={"stage1_trial": 7, "n_failed": 3, "n_runs": 9, "reasons": ["diverged: residual above 1 rad"],
                    "per_condition": {"p10": ok, "p50": dict(ok, rho_star_mean=7.0e-5), "p90": bad}}))
    st2 = open_study(spec, storage, 2)
    for number, p90 in ((7, 2.0e-4), (8, 3.0e-4)):    # at quick, 7 looked fine at p90; paper says no
        st2.add_trial(optuna.trial.create_trial(
            params=params, distributions={k: spec.distributions()[k] for k in params}, values=[-4.0],
            user_attrs={"stage1_trial": number, "n_failed": 0, "n_runs": 9,
                        "per_condition": {"p10": ok, "p50": ok, "p90": dict(ok, rho_star_mean=p90)}}))
    s = report.summary(spec, storage)
    md = report._markdown(spec, s)
    assert "infeasible (3 of 9 runs diverged or failed)" in md
    assert "3/3 diverged or failed" in md and "Why: diverged: residual above 1 rad" in md
    assert s["best_per_condition"]["p50"]["trial"] == 7 and s["best_per_condition"]["p50"]["stage"] == 3
    assert s["best_per_condition"]["p90"]["trial"] == 8 and s["best_per_condition"]["p90"]["stage"] == 2

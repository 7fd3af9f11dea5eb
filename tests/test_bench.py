"""``ristretto-grid bench``: it times the real run at steady state and the
whole-run split (``--run``); these tests check what is timed, never how fast."""
from __future__ import annotations

import pytest

from ristretto_grid.bench import run_bench, run_simulate_bench

SPEC_KEYS = {"atmosphere", "dm", "rwfs", "bwfs", "reconstruction", "control", "piaan"}
SHORT = ["xao.t_switch_s=0.02", "xao.bootstrap_s=0.01"]


def test_bench_times_the_real_sequence_at_steady_state():
    r = run_bench(SHORT, n_frames=40)
    # steady state: the averaging window (B-WFS switch + 20 ms = 40 ms) starts the clock, after
    # the modulated bootstrap and the hand-overs of the same sequence as simulate
    assert r["timed_from_s"] == pytest.approx(0.04)
    assert r["bwfs_on"] and not r["rwfs_modulated"]
    assert r["frames"] >= 40
    assert set(r["breakdown_ms"]) == SPEC_KEYS
    assert sum(r["breakdown_ms"].values()) == pytest.approx(r["ms_per_frame"], rel=0.1)
    assert r["floor_ms"] > 0 and r["floor_ratio"] > 1
    assert set(r["floor_parts_ms"]) == {"pyramid_ffts", "reconstructor_read", "piaan_coupling"}


def test_bench_times_the_adaptive_laws_after_their_first_update():
    # The optimized gains and the predictor are timed in their steady state:
    # the clock starts one frame after their first update (B-WFS switch 20 ms + settle 5 ms +
    # window 30 ms) and runs one update period (20 ms) + 2 frames, so exactly one update of each
    # falls in the timed frames, inside Controller.step (the control share).
    laws = ["xao.gain_mode=optimized", "xao.controller=predictive", "xao.control_settle_s=0.005",
            "xao.gain_window_s=0.03", "xao.predictor_window_s=0.03", "xao.gain_update_s=0.02",
            "xao.predictor_update_s=0.02"]
    r = run_bench(SHORT + laws, n_frames=40)
    assert r["timed_from_s"] == pytest.approx(0.02 + 0.005 + 0.03 + 1 / 4000, abs=1e-4)   # rounded to 0.1 ms
    assert r["frames"] >= 82
    assert r["adaptive_updates"] == {"gain_updates": 1, "predictor_fits": 1}
    assert r["control_law"] == "predictive/optimized"
    assert set(r["breakdown_ms"]) == SPEC_KEYS
    fixed = run_bench(SHORT, n_frames=40)
    assert fixed["adaptive_updates"] == {} and fixed["timed_from_s"] == pytest.approx(0.04)


def test_bench_run_splits_a_whole_simulate():
    r = run_simulate_bench(SHORT + ["duration_s=0.05"])
    assert r["frames"] == 200 and r["n_modulated_frames"] == 40        # 10 ms bootstrap at 4 kHz
    s = r["split_s"]
    assert set(s) == {"calibration_load", "loop_setup", "bootstrap_frames", "optical_gain_probes", "statistics",
                      "psf", "focal_plane", "record", "fourier_psd", "other_frames"}
    assert all(v >= 0 for v in s.values())
    assert s["optical_gain_probes"] > 0                                 # the hand-over probes ran
    assert r["bootstrap_ms_per_frame"] > 0 and r["unmodulated_ms_per_frame"] > 0
    # the run's own figure is the loop's wall time per frame
    assert r["stored_ms_per_frame"] == pytest.approx(r["ms_per_frame"], rel=0.05)

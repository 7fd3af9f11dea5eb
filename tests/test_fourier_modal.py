"""The Fourier model against the end-to-end instrument mode by mode.

* Mode <-> spatial-frequency correspondence (:func:`terms.mode_radius`): a pupil of area ``A``
  has ``A`` degrees of freedom per unit frequency area, so ``n`` KL modes fill the disc
  ``pi k^2 A = n``. Checked on the e2e KL basis: its number of degrees of freedom within 3 cycles
  per pupil (the trace of the low-order filter on the modes) against ``pi (3/D)^2 A``.
* The Fourier model's noise term against the e2e noise propagation
  (:mod:`ristretto_grid.control.noise_theory`, itself checked against the closed loop in
  ``tests/test_noise_theory.py``), per KL-mode bin, on a flat wavefront: tolerance 30 %.
  Measured (Fourier / e2e variance): unmodulated pyramid 0.72 (modes 1-10), 0.79-0.90 (11-1000);
  Zernike pi/8 and pi/2 on modes 1-100 0.77-1.08. Before the mode_radius fix (``A = D^2``) the
  Fourier model's controlled domain held 0.77 x the modes, and the same ratios were 0.52-0.67
  for the pyramid: the noise term failed this check.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from ristretto_grid.config import compose, to_plain
from ristretto_grid.control import noise_theory as nt
from ristretto_grid.fourier import modal, terms
from ristretto_grid.fourier.model import FourierModel
from ristretto_grid.instrument import Instrument

BASE = ["fidelity=quick", "atmosphere.enabled=false", "noise.enabled=true", "piaan.enabled=false",
        "xao.optical_gain=none", "xao.bootstrap_modulation_lod=0", "dm.lodm_enabled=false"]


def test_mode_radius_counts_the_pupil_degrees_of_freedom():
    cfg = compose(BASE + ["xao=baseline", "xao.bwfs.enabled=false"])
    inst = Instrument.build(cfg)
    model = FourierModel(to_plain(cfg))
    dof = float(np.sum(nt.low_order_weights(inst)))          # e2e: 20.9
    k3 = 3.0 / model.diameter_m
    n_area = math.pi * k3 ** 2 * model.pupil_area_m2         # 21.8
    n_square = math.pi * k3 ** 2 * model.diameter_m ** 2      # 28.3 (the old form)
    assert dof == pytest.approx(n_area, rel=0.08), (dof, n_area)
    assert abs(dof / n_square - 1) > 0.2
    assert terms.mode_radius(n_area, model.diameter_m, model.pupil_area_m2) == pytest.approx(k3)
    assert terms.mode_radius(100, 8.0) == pytest.approx(math.sqrt(100 / math.pi) / 8.0)   # default: D^2


CASES = {
    "pyramid-goal": ["xao=goal", "xao.bwfs.enabled=false"],
    "pyramid-baseline": ["xao=baseline", "xao.bwfs.enabled=false"],
    "zernike-pi8": ["xao=baseline"],
    "zernike-pi2": ["xao=baseline", "xao.bwfs.phase_shift_rad=1.5707963267948966"],
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_fourier_noise_term_matches_e2e_noise_propagation(case):
    cfg = compose(BASE + CASES[case])
    inst = Instrument.build(cfg)
    th = nt.instrument_noise_residual(inst, cfg)["var_m2"]
    model = FourierModel(to_plain(cfg))
    res = model.evaluate()
    bins = modal.mode_bin_edges(inst.n_modes, (1, 11, 31, 101, 401))
    four = modal.model_in_mode_bins(model, res, bins)["noise"][0]
    e2e = modal.e2e_in_mode_bins(th, bins)
    for (a, b), f, e in zip(bins, four, e2e):
        assert f / e == pytest.approx(1.0, abs=0.30), (case, a, b, f / e)
    # the whole controlled domain against all the modes
    tot = float(res.wfe_terms_nm["noise"][0]) ** 2 / (th.sum() * 1e18)
    assert tot == pytest.approx(1.0, abs=0.2), tot

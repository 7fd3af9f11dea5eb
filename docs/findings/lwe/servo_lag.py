"""Servo-lag residual of the petal modes under a random LWE: int |E(f)|^2 S(f) df for the integrator's
rejection E and the LWE coefficient PSD S of each time model (lwe.temporal_order 1 and 2), per petal
mode for 300 nm RMS quadrant pistons. Usage: [FC=2] python3 servo_lag.py"""
import os
import numpy as np
from ristretto_grid.servo import Integrator
from ristretto_grid.optics.lwe import coefficient_psd, petal_basis
from ristretto_grid.config import compose
from ristretto_grid.simulate import prepare_instrument
fc = float(os.environ.get("FC", "2.0"))
inst = prepare_instrument(compose(["xao.petal_modes=3"]))
P = petal_basis(inst.pupil, (0,1,2,3), ("piston",)).astype(np.float32)
C = np.array([inst.projection.coefficients(p) for p in P])[:, 1000:]   # (4 quadrants, 3 petal modes)
sig_c = 300e-9 * np.sqrt((C.astype(np.float64) ** 2).sum(axis=0))
for order in (1, 2):
    for rate, d in ((4000.0, 1), (2000.0, 1)):
        f = np.geomspace(1e-3, rate / 2, 200001)
        E2 = np.abs(Integrator(rate_hz=rate, delay_frames=d, gain=1.0).rejection(f)) ** 2
        frac = np.trapezoid(E2 * coefficient_psd(order, f, 1.0, fc), f)
        # the part of the PSD above Nyquist folds in (upper bound: rejection ~ 1 there... up to 2)
        g = np.geomspace(rate / 2, 1e3 * rate, 200001)
        tail = np.trapezoid(coefficient_psd(order, g, 1.0, fc), g)
        print(f"order {order} {rate:.0f} Hz delay {d}: coef RMS nm {np.round(sig_c * 1e9, 1)}, residual fraction "
              f"{np.sqrt(frac):.4f}, pred nm {np.round(sig_c * 1e9 * np.sqrt(frac), 2)}, "
              f"with alias tail {np.round(sig_c * 1e9 * np.sqrt(frac + tail), 2)}")

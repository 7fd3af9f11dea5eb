import numpy as np
from ristretto_grid.servo import Integrator
from ristretto_grid.optics.lwe import gauss_markov_psd, petal_basis
from ristretto_grid.config import compose
from ristretto_grid.simulate import prepare_instrument
inst = prepare_instrument(compose(["xao.petal_modes=3"]))
P = petal_basis(inst.pupil, (0,1,2,3), ("piston",)).astype(np.float32)
C = np.array([inst.projection.coefficients(p) for p in P])[:, 1000:]   # (4 quadrants, 3 petal modes)
sig_c = 300e-9 * np.sqrt((C.astype(np.float64) ** 2).sum(axis=0))
for rate, d in ((4000.0, 1), (2000.0, 1)):
    f = np.geomspace(1e-3, rate / 2, 200001)
    E2 = np.abs(Integrator(rate_hz=rate, delay_frames=d, gain=1.0).rejection(f)) ** 2
    S = gauss_markov_psd(f, 1.0, 2.0)
    frac = np.trapezoid(E2 * S, f)
    # plus the sampled process above Nyquist folds in (OU increments are white): add the tail integral
    tail = 2.0 / (np.pi * 2.0) * (1 / 1) * 2.0 ** 2 / (rate / 2)   # int_{fs/2}^inf 2 fc / (pi f^2) df
    print(rate, d, "coef RMS nm", sig_c * 1e9, "residual fraction", np.sqrt(frac), "pred nm", sig_c * 1e9 * np.sqrt(frac),
          "with alias tail", sig_c * 1e9 * np.sqrt(frac + tail))

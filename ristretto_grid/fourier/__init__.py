"""Fourier (PSD) model of the XAO loop and the PIAAN (SPEC section 8).

Modules: :mod:`.psd` (frequency grid, von Karman spectrum, structure function),
:mod:`.terms` (WFS sensitivity and the fitting / aliasing / servo-lag / noise /
differential-refraction / chromatism PSDs; the loop's transfer functions are
:mod:`ristretto_grid.servo`), :mod:`.control` (optimized gains, ideal-predictor bound),
:mod:`.coupling` (long-exposure fiber coupling from the coherence), :mod:`.model`
(``FourierModel``, ``simulate_fourier``), :mod:`.compare` (``compare_with_fourier``),
:mod:`.inputs` (layers and refraction from the optics modules), :mod:`.modal` (KL-mode bins),
:mod:`.commands` (``ristretto-grid fourier``). Import them from their modules; the package
itself imports nothing.
"""

"""Design search: Optuna over the XAO design space, screened by the Fourier model, confirmed end to end.

``space`` (``conf/search/*.yaml`` -> a validated search), ``objective`` (the score of a
design), ``study`` (the stages, on the sweep's Dask cluster and results store), ``report``
(``search --report-only``), ``commands`` (the ``search`` subcommand).
"""

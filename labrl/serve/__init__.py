"""``labrl serve``: a live local web view of the runs and sweeps under a folder.

``server`` (http.server, JSON endpoints), ``scan`` (the index, run and sweep
pages' data), ``files`` (reading files while they are written), ``awg_osc``
(traces and calibration), ``command`` (the typer command), ``static/`` (the
page, with uPlot vendored so it works without internet).
"""

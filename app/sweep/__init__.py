"""``riskspace sweep``: deterministic what-if replays of recordings over a parameter grid, on Dask.

* :mod:`app.sweep.grid`    the grid (``--grid NAME=v1,v2``), validated by app.runtime.params;
* :mod:`app.sweep.run`     the replays on a Dask ``distributed`` cluster (or serially), the rows;
* :mod:`app.sweep.outputs` DIR/sweep.csv, sweep.parquet (with pyarrow), the figures;
* :mod:`app.sweep.cli`     the command's arguments.
"""

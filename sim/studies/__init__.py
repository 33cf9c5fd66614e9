"""Studies over many runs: sweeps, their reports, benchmarks, Dask clusters, and the methods a run can name."""

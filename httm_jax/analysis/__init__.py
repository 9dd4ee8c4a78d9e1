"""Analysis helpers used by tests and benchmarks (never by the model): comm.py, communication accounting."""

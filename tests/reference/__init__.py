"""Test oracles: plain implementations the package is checked against (not part of ``jaxnav``).

* :mod:`tests.reference.numpy_filter` — the whole default filter in NumPy with analytic
  Jacobians (MATH.md §11), nothing traced or compiled.
* :mod:`tests.reference.dense` — the textbook Kalman update with the dense innovation matrix.

The benchmarks time the package against these (``benchmarks/bench_filter.py``,
``benchmarks/bench_update.py``) and import them from here.
"""

"""Benchmarks of the filter, the environments and training, each figure a ratio to a baseline in the same process.

Run with ``python -m benchmarks`` (``--quick`` for a short version, ``--out DIR`` for JSON); see
:mod:`benchmarks.run`.
"""

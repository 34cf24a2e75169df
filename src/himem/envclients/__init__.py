"""Benchmark clients that run in the benchmark's own environment (its simulator pins), against ``himem serve``.

Everything here imports with numpy, websockets and msgpack alone (no torch, no himem model code): the
environments are built with ``make env-<benchmark>`` and hold himem installed with ``--no-deps``.
"""

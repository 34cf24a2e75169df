"""Fault probes: each module here holds ``PROBES``, a list of ``Probe`` (name, what must hold, a function).

``benchmarks/bench_faults.py`` runs every probe in a fresh temporary directory and prints probe / expected /
observed / pass. A probe function takes that directory and returns ``(passed, observed)``; an exception it does
not catch counts as a failure whose observed text is the exception.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Probe:
    name: str  # short id, e.g. "store/clean-during-write"
    expected: str  # what must hold, one line
    run: Callable[[Path], tuple[bool, str]]  # tmp dir -> (passed, what was observed, one line)
    slow: bool = False  # skipped by --fast

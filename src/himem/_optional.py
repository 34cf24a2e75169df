"""Lazy import of optional dependencies with a one-line message naming the extra to install."""

from __future__ import annotations

import importlib
from types import ModuleType

from himem.errors import MissingExtraError


def require(module: str, extra: str, purpose: str = "") -> ModuleType:
    """Import ``module`` or raise MissingExtraError naming ``pip install 'himem[extra]'``."""
    try:
        return importlib.import_module(module)
    except ImportError as e:  # pragma: no cover - message path tested with a fake module
        what = f" (needed for {purpose})" if purpose else ""
        raise MissingExtraError(
            f"optional dependency '{module}' is not installed{what}: run `pip install -e '.[{extra}]'` "
            f"(import error: {e})"
        ) from None

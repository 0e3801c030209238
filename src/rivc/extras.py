"""Optional dependencies, imported when a command needs them (pyproject's extras).

``require("nir", "nir")`` returns the module, or raises :class:`MissingExtra` with one line
that says what to install; the CLI prints that line and exits with status 2.
"""

from __future__ import annotations

import importlib
from types import ModuleType


class MissingExtra(ImportError):
    """An optional dependency is not installed; the message says which extra brings it."""


def require(module: str, extra: str, *, purpose: str = "") -> ModuleType:
    """Import ``module`` or raise :class:`MissingExtra` naming ``pip install 'rivc[extra]'``."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        what = f" for {purpose}" if purpose else ""
        raise MissingExtra(
            f"'{module}' is needed{what} but is not installed ({e}); install it with: "
            f"pip install 'rivc[{extra}]'") from None

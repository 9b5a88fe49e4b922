"""The optional extras (pyproject's ``[project.optional-dependencies]``) and the one line a command prints
when it needs one that is not installed (docs/development.md, "Install and the extras").

torch (``learning``) and matplotlib (``plots``) are imported only where a command trains or plots, so the
vehicle, the plant and the other ground tools run without them. A command that needs one checks first
(:func:`require_extra`, without importing it); one that reaches the import anyway is answered the same way
by :func:`morph_core.cliargs.run_guarded` (:func:`missing_extra`).
"""

from __future__ import annotations

import importlib.util

from .errors import MissingExtraError

DISTRIBUTION = "morph-sitl"
EXTRAS = {"learning": "torch", "plots": "matplotlib"}  # extra -> the top-level module it installs


def needs_text(what: str, extra: str) -> str:
    """The one line: ``what`` (a command) needs ``extra`` and how to install it."""
    return f"{what} needs the {extra} extra: pip install '{DISTRIBUTION}[{extra}]'"


def installed(extra: str) -> bool:
    """Whether the module of ``extra`` can be imported here (found, not imported)."""
    try:
        return importlib.util.find_spec(EXTRAS[extra]) is not None
    except (ImportError, ValueError):  # a finder that refuses it, or a half-removed install
        return False


def require_extra(extra: str, what: str) -> None:
    """MissingExtraError (one line, exit 2 through run_guarded) unless ``extra`` is installed."""
    if not installed(extra):
        raise MissingExtraError(needs_text(what, extra))


def missing_extra(exc: ImportError) -> str | None:
    """The extra whose module ``exc`` failed to import, or None (another module: a bug, not an install)."""
    name = (exc.name or "").partition(".")[0]
    return next((extra for extra, module in EXTRAS.items() if module == name), None)

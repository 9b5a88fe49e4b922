"""Former names of public fields, kept for one release with a DeprecationWarning naming the new one.

A dataclass whose field was renamed keeps the old name as a read-only property
(:func:`renamed_attribute`) and takes the old keyword in its ``__init__`` (through
:func:`renamed_keyword`). The names and their release are listed in docs/development.md ("Names").
"""

from __future__ import annotations

import warnings
from typing import Any

#: a keyword not given (a sentinel, so that None still reaches a field as a value)
NOT_GIVEN: Any = object()


def warn_renamed(owner: str, old: str, new: str, stacklevel: int = 3) -> None:
    """Warn that ``owner.old`` is deprecated in favour of ``owner.new``; ``stacklevel`` 3 names the
    caller of the function that calls this one."""
    warnings.warn(f"{owner}.{old} is deprecated: use {owner}.{new}", DeprecationWarning, stacklevel=stacklevel)


def renamed_attribute(owner: str, old: str, new: str) -> property:
    """A read-only property ``old`` that warns and returns the attribute ``new``."""

    def get(self) -> Any:
        warn_renamed(owner, old, new)
        return getattr(self, new)

    return property(get, doc=f"Deprecated: ``{new}``.")


def renamed_keyword(owner: str, old: str, new: str, value: Any, old_value: Any) -> Any:
    """The value of a field whose keyword was renamed from ``old`` to ``new``: ``value`` when only the
    new one was given, ``old_value`` (with the warning) when only the old one was; TypeError for both.
    Call it only when ``old_value`` is not :data:`NOT_GIVEN` (the common path stays one comparison)."""
    if value is not NOT_GIVEN:
        raise TypeError(f"{owner}() got both {new} and {old}, its deprecated name")
    warn_renamed(owner, old, new, stacklevel=4)
    return old_value

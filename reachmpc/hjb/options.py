"""Parsing of the solver's named options (schemes, Hamiltonians, boundaries, policies) as values."""

from __future__ import annotations

import enum


def parse_option(cls: type[enum.Enum], value, field: str, what: str, aliases: dict | None = None):
    """``value`` as a member of the string enum ``cls`` (a member, or its case-insensitive name or
    alias); else one ``ValueError`` naming ``field`` and the choices."""
    if isinstance(value, cls):
        return value
    key = str(value).lower()
    key = (aliases or {}).get(key, key)
    try:
        return cls(key)
    except ValueError:
        names = ", ".join(repr(m.value) for m in cls)
        raise ValueError(f"{field}: unknown {what} {value!r}; use one of {names}") from None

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


class Scheme(enum.Enum):
    """Spatial upwind scheme (value = its name in :class:`~reachmpc.hjb.SolverSettings`)."""

    UPWIND1 = "upwind1"
    ENO2 = "eno2"
    MINMOD2 = "minmod2"  # ENO2's stencils, the second-difference correction limited by minmod
    ENO3 = "eno3"
    WENO5 = "weno5"

    @property
    def half_width(self) -> int:
        """Ghost cells needed on each side of an axis."""
        return {"upwind1": 1, "eno2": 2, "minmod2": 2, "eno3": 3, "weno5": 3}[self.value]

    @property
    def order(self) -> int:
        """Formal order on smooth data."""
        return {"upwind1": 1, "eno2": 2, "minmod2": 2, "eno3": 3, "weno5": 5}[self.value]

    @classmethod
    def parse(cls, value) -> "Scheme":
        return parse_option(cls, value, "scheme", "scheme",
                            aliases={"first_order": "upwind1", "upwind": "upwind1", "weno": "weno5"})

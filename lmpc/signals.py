"""Named, unit-carrying signal descriptions.

Every array that crosses a module boundary says what its columns are: a tuple of :class:`SignalSpec`.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SignalSpec:
    """One signal: its name, its unit and a nominal magnitude (used for scaling)."""

    name: str
    unit: str
    nominal: float = 1.0

    def __str__(self) -> str:  # pragma: no cover - trivial
        return f"{self.name} [{self.unit}]"


def names(specs: tuple[SignalSpec, ...]) -> tuple[str, ...]:
    """Names of a tuple of signal specs."""
    return tuple(s.name for s in specs)

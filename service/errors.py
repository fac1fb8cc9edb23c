"""The project's exceptions: a small tree on built-ins.

HTTP status codes never appear here; the API layer maps these to responses, the CLI to exit codes.
Every error carries :class:`Reason` items: which field or constraint failed, what was wrong, and
what would fix it.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Reason:
    """One failed field or constraint."""

    field: str
    """Where: a dotted path into the scenario (``limits.max_force_N``) or a constraint name."""
    message: str
    """What is wrong, in words a user can act on."""
    fix: str | None = None
    """What would fix it, where we can say."""

    def __str__(self) -> str:
        text = f"{self.field}: {self.message}"
        return f"{text} (fix: {self.fix})" if self.fix else text

    def to_dict(self) -> dict[str, str | None]:
        """JSON form: ``{"field", "message", "fix"}``."""
        return {"field": self.field, "message": self.message, "fix": self.fix}


class FleetError(Exception):
    """Base of every error this project raises on purpose; carries one or more reasons."""

    def __init__(self, reasons: list[Reason] | Reason | str) -> None:
        if isinstance(reasons, str):
            reasons = [Reason("input", reasons)]
        elif isinstance(reasons, Reason):
            reasons = [reasons]
        self.reasons: list[Reason] = list(reasons)
        super().__init__("; ".join(str(r) for r in self.reasons))


class ScenarioError(FleetError, ValueError):
    """A scenario is malformed or asks for something impossible."""


class UnsafePlanError(ScenarioError):
    """A scenario parses, but its plan violates a constraint; the reasons name each violation."""


class PlanFileError(FleetError, ValueError):
    """A plan file (``fleet check``, ``fleet sample``) is malformed."""


class RequestError(FleetError, ValueError):
    """A request's parameter (a command-line flag, a query parameter) is out of range; the
    reason's field names the parameter (``dt``)."""

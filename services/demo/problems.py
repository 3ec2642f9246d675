"""Problems found in a bundle, an archive or an import: where, what, and how to fix it.

Every user-facing check in ``services.demo`` reports :class:`Problem` values
rather than raising; the typed exceptions (:class:`BundleError`,
``UnsafeArchiveError``) carry a list of them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, TypeVar

from pydantic import ValidationError

T = TypeVar("T")


@dataclass(frozen=True)
class Problem:
    """One defect: ``where`` locates it (``file[:detail]``), ``hint`` says how to fix it."""

    where: str
    problem: str
    hint: str

    def as_dict(self) -> dict[str, str]:
        return asdict(self)

    def __str__(self) -> str:
        return f"{self.where}: {self.problem} (hint: {self.hint})"


class BundleError(Exception):
    """A bundle (or one of its files) cannot be read; ``problems`` says why and where."""

    def __init__(self, problems: Sequence[Problem]):
        self.problems = list(problems)
        super().__init__("; ".join(str(p) for p in self.problems) or "unreadable bundle")


def format_loc(loc: Sequence[int | str]) -> str:
    """Pydantic error location as a field path: ``("segments", 2, "end")`` -> ``segments[2].end``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


_HINTS = {
    "missing": "add this required field",
    "extra_forbidden": "remove this field; it is not part of the format (check its spelling)",
    "literal_error": "use one of the allowed values",
    "greater_than": "use a larger value",
    "greater_than_equal": "use a larger value",
    "less_than": "use a smaller value",
    "less_than_equal": "use a smaller value",
    "string_pattern_mismatch": "use only letters, digits, '_' and '-'",
}


def problems_from_validation_error(exc: ValidationError, file: str) -> list[Problem]:
    """One :class:`Problem` per pydantic error, located as ``<file>:<field path>``."""
    problems = []
    for err in exc.errors():
        loc = format_loc(err.get("loc", ()))
        where = f"{file}:{loc}" if loc else file
        msg = str(err.get("msg", "invalid value"))
        if err.get("type") not in ("missing",) and "input" in err:
            msg = f"{msg} (got {_short(err['input'])})"
        hint = _HINTS.get(
            str(err.get("type")), "fix this value to match the documented schema (docs/demo-bundle.md)"
        )
        problems.append(Problem(where, msg, hint))
    return problems


MAX_REPORTED = 3  # individual locations reported per kind of defect before summarising


class ProblemCollector:
    """Accumulates problems; :meth:`guard` turns a crashing check into one more problem."""

    def __init__(self) -> None:
        self.problems: list[Problem] = []

    def add(self, where: str, problem: str, hint: str) -> None:
        self.problems.append(Problem(where, problem, hint))

    def extend(self, problems: Sequence[Problem]) -> None:
        self.problems.extend(problems)

    def guard(self, where: str, check: Callable[..., T], *args: Any) -> T | None:
        """Run ``check(*args)``; an unexpected exception becomes a problem at ``where``."""
        try:
            return check(*args)
        except Exception as exc:  # a validator must survive any input; the problem says what broke
            self.add(
                where,
                f"could not be checked ({type(exc).__name__}: {_short(str(exc), 200)})",
                "the file is probably damaged or of the wrong kind; re-export it",
            )
            return None

    def limited(
        self,
        first: Sequence[tuple[str, str]],
        total: int,
        hint: str,
        summary_where: str,
        summary: Callable[[int], str],
    ) -> None:
        """Report up to :data:`MAX_REPORTED` of the ``first`` ``(where, problem)`` items of ``total``
        defects of one kind, then one summary problem (``summary(rest)``) for the others."""
        reported = list(first[:MAX_REPORTED])
        for where, problem in reported:
            self.add(where, problem, hint)
        rest = total - len(reported)
        if rest > 0:
            self.add(summary_where, summary(rest), hint)

"""Counts the cases of the fault and bad-input matrix; conftest prints them at the end of the run
(also under pytest-xdist: each report carries the cases its test recorded)."""

CASES: list[tuple[str, str, bool]] = []


def record(group: str, case: str, passed: bool) -> None:
    CASES.append((group, case, bool(passed)))


def drain() -> list[tuple[str, str, bool]]:
    out = list(CASES)
    CASES.clear()
    return out

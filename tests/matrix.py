"""Counts the cases of the fault and bad-input matrix; conftest prints them at the end."""
CASES: list[tuple[str, str, bool]] = []


def record(group: str, case: str, passed: bool) -> None:
    CASES.append((group, case, bool(passed)))

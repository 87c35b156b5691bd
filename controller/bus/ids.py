"""Servo ID lists as users type them on the command line: '1-8', '1,3,5-7'."""

from __future__ import annotations


def parse_ids(spec: str) -> list[int]:
    """'1-8' or '1,3,5-7' → [1, 2, …]; ValueError naming the spec when it is not distinct IDs 0-252."""
    ids: list[int] = []
    try:
        for part in spec.split(","):
            part = part.strip()
            if not part:
                continue
            if "-" in part:
                a, b = part.split("-", 1)
                ids.extend(range(int(a), int(b) + 1))
            else:
                ids.append(int(part))
    except ValueError:
        ids = []
    if not ids or any(not 0 <= i <= 252 for i in ids) or len(set(ids)) != len(ids):
        raise ValueError(f"{spec!r}: give distinct servo IDs 0-252, e.g. 1-8 or 1,2,5")
    return ids

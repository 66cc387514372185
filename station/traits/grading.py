"""Grades from the profile's thresholds (docs/config.md `traits.grading`).

A grade is only given when every trait it needs was measured: a missing trait makes the
plant "not graded: <why>", with the report's own message as the why, never a grade
earned by a null.
"""

from __future__ import annotations


def grade(values: dict, grading, messages: list[str]) -> dict:
    """{"graded": bool, "grade": str | None, "reason": str | None, "example": bool, "text": str}."""
    if grading is None or not grading.grades:
        return _not("the profile sets no grades", False)
    needed = []
    for g in grading.grades:
        needed += [k for k in (*g.min, *g.max) if k not in needed]
    missing = [k for k in needed if values.get(k) is None]
    if missing:
        why = messages[0] if messages else f"{', '.join(missing)} not measured"
        return _not(f"{', '.join(missing)} not measured ({why})" if messages else why, grading.example)
    for g in grading.grades:
        if all(values[k] >= v for k, v in g.min.items()) and all(values[k] <= v for k, v in g.max.items()):
            return _given(g.name, grading.example)
    return _given(grading.otherwise, grading.example)


def _given(name: str, example: bool) -> dict:
    text = f"grade {name}" + (" (example thresholds)" if example else "")
    return {"graded": True, "grade": name, "reason": None, "example": example, "text": text}


def _not(reason: str, example: bool) -> dict:
    return {"graded": False, "grade": None, "reason": reason, "example": example, "text": f"not graded: {reason}"}

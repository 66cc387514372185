"""Grades from the profile's thresholds (docs/config.md `traits.grading`).

A grade is only given when every trait it needs was measured: a missing trait makes the
plant "not graded: <why>", with the report's own message as the why, never a grade
earned by a null.
"""

from __future__ import annotations

# what the front panel's 20 characters call each trait ("not graded: no height")
SHORT_NAMES = {"plant_height_mm": "height", "ground_diameter_mm": "diameter", "stem_length_mm": "stem length",
               "height_diameter_ratio": "ratio", "leaf_area_mm2": "leaf area", "crown_width_mm": "crown width",
               "crown_height_mm": "crown height"}
# the words the traits' messages use for them
_MESSAGE_WORDS = {"plant_height_mm": "height", "ground_diameter_mm": "diameter", "stem_length_mm": "length",
                  "height_diameter_ratio": "ratio", "leaf_area_mm2": "leaf area"}


def grade(values: dict, grading, messages: list[str]) -> dict:
    """{"graded": bool, "grade": str | None, "reason": str | None, "example": bool, "text": str,
    "panel": str}: `text` says why in full (the report, the sheet), `panel` in a few words
    (the front panel's Ready screen)."""
    if grading is None or not grading.grades:
        return _not("the profile sets no grades", False)
    needed = []
    for g in grading.grades:
        needed += [k for k in (*g.min, *g.max) if k not in needed]
    missing = [k for k in needed if values.get(k) is None]
    if missing:
        word = _MESSAGE_WORDS.get(missing[0], missing[0])
        # the message that says this trait was not measured, else any that says one was not
        said = [m for m in messages if "not measured" in m]
        why = next((m for m in said if word in m), (said or messages or [None])[0])
        reason = f"{', '.join(missing)} not measured" + (f" ({why})" if why else "")
        short = "no " + ", ".join(SHORT_NAMES.get(k, k) for k in missing)
        return _not(reason, grading.example, short)
    for g in grading.grades:
        if all(values[k] >= v for k, v in g.min.items()) and all(values[k] <= v for k, v in g.max.items()):
            return _given(g.name, grading.example)
    return _given(grading.otherwise, grading.example)


def _given(name: str, example: bool) -> dict:
    text = f"grade {name}" + (" (example thresholds)" if example else "")
    return {"graded": True, "grade": name, "reason": None, "example": example, "text": text, "panel": text}


def _not(reason: str, example: bool, short: str | None = None) -> dict:
    return {"graded": False, "grade": None, "reason": reason, "example": example, "text": f"not graded: {reason}",
            "panel": f"not graded: {short or reason}"}

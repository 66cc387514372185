"""Print a benchmark's figures as a table and write them as JSON, the same numbers."""

from __future__ import annotations

from station.atomic import write_json_atomic


def _flatten(prefix: str, value, rows: list[tuple[str, str]]) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, rows)
    elif isinstance(value, float):
        rows.append((prefix, f"{value:.4g}"))
    else:
        rows.append((prefix, str(value)))


def format_table(title: str, figures: dict) -> str:
    rows: list[tuple[str, str]] = []
    _flatten("", figures, rows)
    width = max((len(k) for k, _ in rows), default=0)
    lines = [title, "-" * max(len(title), width + 12)]
    lines += [f"{k.ljust(width)}  {v}" for k, v in rows]
    return "\n".join(lines)


def emit(title: str, figures: dict, json_path: str | None) -> None:
    print(format_table(title, figures))
    if json_path:
        write_json_atomic(json_path, figures)
        print(f"figures written to {json_path}")

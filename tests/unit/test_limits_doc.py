"""docs/limits.md's table of parameter ranges is written from the code, and checked against it.

One source: the API's request schemas (``CouplingSettings``, ``GestureSettings``: what a
request is refused with) for the coaching parameters, ``LIMIT_RANGES`` for the limiter's, and
the paper's values from ``PAPER_COUPLING`` / ``GestureParameters``. The table sits between the
two ``ranges`` markers of docs/limits.md; after changing a range, rewrite it with

    .venv/bin/python -m tests.unit.test_limits_doc
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

DOC = Path(__file__).resolve().parents[2] / "docs" / "limits.md"
BEGIN = "<!-- ranges: generated from the code by tests/unit/test_limits_doc.py; do not edit by hand -->"
END = "<!-- end of ranges -->"

#: Row label of each parameter (the paper's words), in the table's order.
LABELS = {
    "gamma": "`gamma` (field strength)",
    "eta": "`eta` (gate steepness, 1/m)",
    "r_m": "`r_m` (gate radius, m)",
    "beta": "`beta` (angular factor, only `abs(beta)` is used)",
    "xi_push": "`xi_push` (m)",
    "xi_pull": "`xi_pull` (m)",
    "margin_fraction": "`margin_fraction`",
    "acceleration_time": "`acceleration_time` (s)",
    "jerk_time": "`jerk_time` (s)",
}


def _number(v: float) -> str:
    if abs(v - round(v)) < 1e-12:
        return str(int(round(v)))
    for name, k in (("pi", math.pi),):  # the paper writes beta as a multiple of 1/pi
        if abs(v * k - round(v * k)) < 1e-9:
            return f"{int(round(v * k))}/{name}"
    return f"{v:g}"


def _interval(bounds: dict) -> str:
    """``0 < x <= 1000`` style, from a JSON schema's bounds."""
    low = (
        f"{_number(bounds['exclusiveMinimum'])} <"
        if "exclusiveMinimum" in bounds
        else f"{_number(bounds['minimum'])} <="
    )
    high = (
        f"< {_number(bounds['exclusiveMaximum'])}"
        if "exclusiveMaximum" in bounds
        else f"<= {_number(bounds['maximum'])}"
    )
    return f"{low} x {high}"


def _schema_bounds(model) -> dict[str, dict]:
    out = {}
    for name, prop in model.model_json_schema()["properties"].items():
        number = next(p for p in prop.get("anyOf", [prop]) if p.get("type") == "number")
        out[name] = {
            k: number[k] for k in ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum") if k in number
        }
    return out


def render() -> str:
    """The table, from the code."""
    from server.coaching.parameters import LIMIT_RANGES, PAPER_COUPLING, GestureParameters, LimitParameters
    from server.wire.protocol import CouplingSettings, GestureSettings

    planar, talos = PAPER_COUPLING["planar3"], PAPER_COUPLING["talos_left_arm"]
    rows = []
    for name, bounds in _schema_bounds(CouplingSettings).items():
        paper = f"{_number(getattr(planar, name))} (planar), {_number(getattr(talos, name))} (Talos)"
        rows.append((name, _interval(bounds), "API request (422 outside)", paper))
    for name, bounds in _schema_bounds(GestureSettings).items():
        rows.append((name, _interval(bounds), "API request (422 outside)", _number(getattr(GestureParameters(), name))))
    for name, (lo, hi) in LIMIT_RANGES.items():
        default = _number(getattr(LimitParameters(), name))
        rows.append(
            (
                name,
                _interval({"minimum": lo, "maximum": hi}),
                "limiter settings (not an API field)",
                f"default {default}",
            )
        )
    lines = [BEGIN, "| parameter | accepted values | where | paper / default |", "| --- | --- | --- | --- |"]
    lines += [f"| {LABELS.get(n, f'`{n}`')} | `{r}` | {w} | {p} |" for n, r, w, p in rows]
    lines.append(END)
    return "\n".join(lines)


def _split(text: str) -> tuple[str, str, str]:
    head, sep, rest = text.partition(BEGIN)
    assert sep, f"docs/limits.md has no {BEGIN!r} marker"
    block, sep, tail = rest.partition(END)
    assert sep, f"docs/limits.md has no {END!r} marker"
    return head, BEGIN + block + END, tail


def test_the_ranges_table_of_docs_limits_is_the_codes():
    _, block, _ = _split(DOC.read_text())
    assert block == render(), (
        "docs/limits.md's ranges table differs from the code: rewrite it with "
        "`.venv/bin/python -m tests.unit.test_limits_doc`"
    )


def test_the_table_says_what_the_api_refuses():
    """Exclusive bounds are shown as such: the API refuses eta = 0 and r_m = 0."""
    import pytest
    from pydantic import ValidationError

    from server.wire.protocol import CouplingSettings

    table = render()
    assert "| `0 < x <= 1000` |" in table.split("`eta`")[1].splitlines()[0]
    assert "| `0 < x <= 10` |" in table.split("`r_m`")[1].splitlines()[0]
    for name in ("eta", "r_m"):
        with pytest.raises(ValidationError):
            CouplingSettings(**{name: 0.0})
    CouplingSettings(gamma=0.0, beta=-10.0)  # inclusive ones take their bound


if __name__ == "__main__":  # rewrite the table in docs/limits.md
    head, _, tail = _split(DOC.read_text())
    DOC.write_text(head + render() + tail)
    print(f"wrote the ranges table of {DOC}", file=sys.stderr)

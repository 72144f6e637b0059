"""Verdicts and rounds: the checks a row is judged by, and one row of several rounds.

A :class:`Check` is a target and a judge of a row; ``issue`` says whether the target is
the issue's own ("Done when") or one added here (what a robust relay must also show:
every message closed with its RFC 6455 code, every refusal counted...). Rounds merge
into medians, except what must not be averaged away: tracebacks (summed), slots held
after and the exit status (the worst round's).
"""

from __future__ import annotations

import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

DELIVERY = 0.999
P99_MS = 20.0


@dataclass(frozen=True)
class Check:
    """A verdict: ``judge(row)`` gives the measured value as text and whether it met
    ``target``; ``issue`` says the target is the issue's own (not one added here)."""

    name: str
    target: str
    judge: Callable[[dict[str, Any]], tuple[str, bool]]
    issue: bool = True


def _median(values: list[Any]) -> Any:
    nums = [v for v in values if isinstance(v, int | float) and not isinstance(v, bool)]
    if not nums:
        return values[0] if values else None
    m = statistics.median_low(nums) if all(isinstance(v, int) for v in nums) else None
    return m if m is not None else round(statistics.median(nums), 3)


def _median_dict(dicts: list[dict[str, Any]]) -> dict[str, Any]:
    keys: list[str] = []
    for d in dicts:
        keys.extend(k for k in d if k not in keys)
    out: dict[str, Any] = {}
    for k in keys:
        values = [d.get(k) for d in dicts]
        if all(isinstance(v, dict) for v in values):
            out[k] = _median_dict(values)  # type: ignore[arg-type]
        else:
            out[k] = _median([v if v is not None else 0 for v in values])
    return out


WORST = ("tracebacks",)


def merge(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    """One row of several rounds: medians; tracebacks summed; held slots, exit status
    and aliveness the worst seen."""
    if len(rounds) == 1:
        return dict(rounds[0])
    row = _median_dict(rounds)
    row["tracebacks"] = sum(int(r["tracebacks"]) for r in rounds)
    row["held_after"] = {
        k: max(int(r["held_after"][k]) for r in rounds)
        for k in ("connections", "pending", "subscribers")
    }
    row["relay_alive"] = all(r["relay_alive"] for r in rounds)
    row["relay_exit"] = next((r["relay_exit"] for r in rounds if r["relay_exit"] != 0), 0)
    row["honest_closed"] = max(int(r["honest_closed"] or 0) for r in rounds)
    keep = (
        "delivered_pct",
        "p50_ms",
        "p99_ms",
        "source_p99_ms",
        "loop_held_10ms",
        "rss_start_mb",
        "rss_peak_mb",
        "tracebacks",
    )
    row["rounds"] = [{k: r.get(k) for k in keep} for r in rounds]
    return row


def common_checks() -> tuple[Check, ...]:
    """What every scenario must show whatever its own target."""

    def tracebacks(row: dict[str, Any]) -> tuple[str, bool]:
        return str(row["tracebacks"]), row["tracebacks"] == 0

    def serving(row: dict[str, Any]) -> tuple[str, bool]:
        ok = row["relay_alive"] and row["relay_exit"] == 0 and not row["honest_closed"]
        text = f"alive {row['relay_alive']}, exit {row['relay_exit']}, "
        return text + f"honest closed {row['honest_closed']}", bool(ok)

    def slots(row: dict[str, Any]) -> tuple[str, bool]:
        held = row["held_after"]
        text = f"{held['connections']}/{held['pending']}/{held['subscribers']}"
        return text, not any(held.values())

    return (
        Check("tracebacks in the relay's log", "0", tracebacks),
        Check(
            "relay still serving",
            "alive, exit 0 on SIGTERM, no honest one closed",
            serving,
            issue=False,
        ),
        Check("held after (connections/pending/hub subscribers)", "0/0/0", slots, issue=False),
    )


def delivery_checks() -> tuple[Check, ...]:
    """The issue's figures for honest subscribers during the cost floods."""

    def delivered(row: dict[str, Any]) -> tuple[str, bool]:
        d = row["delivered_pct"]
        return f"{d}%", d is not None and d >= 100 * DELIVERY

    def p99(row: dict[str, Any]) -> tuple[str, bool]:
        p = row["p99_ms"]
        return f"{p} ms", p is not None and p < P99_MS

    return (
        Check("honest delivered (worst subscriber)", ">= 99.9%", delivered),
        Check("honest p99", "< 20 ms", p99),
    )


def judge(checks: Sequence[Check], row: dict[str, Any]) -> dict[str, Any]:
    """The row with its checks (``checks``, then :func:`common_checks`) and verdict."""
    results = []
    for check in (*checks, *common_checks()):
        measured, ok = check.judge(row)
        results.append(
            {
                "check": check.name,
                "target": check.target,
                "measured": measured,
                "ok": bool(ok),
                "issue": check.issue,
            }
        )
    row["checks"] = results
    row["verdict"] = "pass" if all(r["ok"] for r in results) else "FAIL"
    return row

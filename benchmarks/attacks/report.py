"""The attack benchmark's table (terminal and markdown) and its JSON document."""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
from pathlib import Path
from typing import Any

from benchmarks.attacks.core import HONEST_QUERY
from benchmarks.attacks.procs import NICE, ROOT

COLUMNS = (
    "scenario",
    "honest delivered %",
    "p50 / p99 ms",
    "p99 since sent ms",
    "loop held > 10 ms",
    "RSS start / peak MB",
    "refused by reason",
    "held after (conn/pend/subs)",
    "tracebacks",
    "verdict",
)


def _num(x: Any, fmt: str = "{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def refused_text(row: dict[str, Any]) -> str:
    """Refusals from /api/status; /metrics' own figures where they differ (it has no
    ``variants``: the hub counts those)."""
    status = row.get("refused") or {}
    text = ", ".join(f"{k} {v}" for k, v in sorted(status.items())) or "none"
    metrics = row.get("refused_metrics") or {}
    same = {k: v for k, v in status.items() if k != "variants"} == metrics
    return text if same else f"{text} (/metrics: {metrics})"


def cells(row: dict[str, Any]) -> list[str]:
    if "error" in row:
        return [row["scenario"], *["-"] * (len(COLUMNS) - 2), f"FAIL ({row['error'][:60]})"]
    if row["scenario"] == "whole-run":
        return ["whole run", *[""] * (len(COLUMNS) - 3), str(row["tracebacks"]), row["verdict"]]
    held = row["held_after"]
    failed = [c["check"] for c in row["checks"] if not c["ok"]]
    verdict = row["verdict"] + (f": {'; '.join(failed)}" if failed else "")
    return [
        row["scenario"],
        _num(row["delivered_pct"], "{:.2f}"),
        f"{_num(row['p50_ms'], '{:.1f}')} / {_num(row['p99_ms'], '{:.1f}')}",
        _num(row.get("source_p99_ms"), "{:.1f}"),
        _num(row.get("loop_held_10ms"), "{:.0f}"),
        f"{row['rss_start_mb']:.0f} / {row['rss_peak_mb']:.0f}",
        refused_text(row),
        f"{held['connections']}/{held['pending']}/{held.get('subscribers', 0)}",
        str(row["tracebacks"]),
        verdict,
    ]


def markdown_table(rows: list[dict[str, Any]]) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(c.replace("|", "/") for c in cells(r)) + " |" for r in rows]
    return "\n".join(lines)


def _figures(value: Any) -> str:
    return json.dumps(value, separators=(", ", ": "), default=str)


def details(rows: list[dict[str, Any]]) -> str:
    """Per scenario: what it does, its checks, its own figures."""
    out = []
    for row in rows:
        out.append(f"### {row['scenario']}\n\n{row.get('what', '')}\n")
        if "error" in row:
            out.append(f"Did not complete: `{row['error']}`\n")
            continue
        for c in row.get("checks", []):
            mark = "ok" if c["ok"] else "**FAILED**"
            source = "" if c["issue"] else " (added here, not the issue's)"
            out.append(
                f"- {c['check']}{source}: target {c['target']}; measured {c['measured']}: {mark}"
            )
        if row["scenario"] != "whole-run":
            extra = {
                k: row.get(k)
                for k in (
                    "window_s",
                    "relay_cpu_pct",
                    "relay_cpu_wait_pct",
                    "honest_closed",
                    "source_hz_seen",
                    "ingest",
                    "evicted",
                    "stalled_closed",
                    "load_avg",
                    "honest_missing_runs",
                    "simulator",
                )
                if k in row
            }
            out.append(f"- figures: `{_figures(row.get('figures', {}))}`")
            out.append(f"- relay and honest: `{_figures(extra)}`")
            if row.get("rounds"):
                out.append(f"- rounds: `{_figures(row['rounds'])}`")
        out.append("")
    return "\n".join(out)


def machine() -> dict[str, Any]:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    ).stdout.strip()
    return {
        "nproc": os.cpu_count(),
        "python": platform.python_version(),
        "kernel": platform.release(),
        "commit": commit,
        "load_avg_at_start": [round(x, 2) for x in os.getloadavg()],
    }


def document(rows: list[dict[str, Any]], quick: bool, started: float) -> dict[str, Any]:
    return {
        "benchmark": "attacks",
        "date": datetime.date.today().isoformat(),
        "started": datetime.datetime.fromtimestamp(started).isoformat(timespec="seconds"),
        "quick": quick,
        "machine": machine(),
        "method": {**METHOD, "priorities": METHOD["priorities"].format(nice=NICE["value"])},
        "rows": rows,
    }


METHOD = {
    "source": "relay simulate --listen 127.0.0.1:0 (59 bones, 120 Hz), its own process, "
    "or a hostile upstream (benchmarks/attacks/hostile.py)",
    "relay": "relay serve --source tcp://127.0.0.1:P --ws 127.0.0.1:0, default limits",
    "honest": f"100 WebSocket subscribers of ?{HONEST_QUERY} in a third process, from "
    "127.0.1.1-10, raw RFC 6455 client; delivery = distinct source frame indices "
    "(the simulator's own) got / the window's range, worst subscriber; latency = receipt "
    "minus the relay's t (its arrival at the relay); 'since sent' = receipt minus the "
    "frame's place on the simulator's 120 Hz schedule, which also counts the time a frame "
    "waited in the relay's socket while the relay was busy (and the simulator's own "
    "lateness); 'loop held > 10 ms' = how often in the window the relay's event loop ran "
    "10 ms or more without looking at its sockets (relay_loop_busy_seconds in /metrics)",
    "priorities": "relay, source and honest subscribers at nice {nice} (as on machines of "
    "their own), the attacker and hostile upstreams at 0; the relay's CPU and its wait "
    "for a CPU are in every row",
    "window": "20 s per round (3 s with --quick); medians over rounds",
}


def write(doc: dict[str, Any], json_path: Path, md_path: Path) -> None:
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(doc, indent=1, default=str) + "\n")
    md_path.write_text(markdown(doc))


def markdown(doc: dict[str, Any]) -> str:
    rows = doc["rows"]
    m = doc["machine"]
    head = [
        f"# Attack benchmark, {doc['date']}{' (quick)' if doc['quick'] else ''}",
        "",
        "Generated by `python -m benchmarks.attacks` (benchmarks/attacks/); figures in "
        f"the JSON beside this file. Machine: {m['nproc']} cores (shared), Python "
        f"{m['python']}, Linux {m['kernel']}, commit {m['commit']}, load average "
        f"{m['load_avg_at_start'][0]} at the start.",
        "",
        *(f"- {k}: {v}" for k, v in doc["method"].items()),
        "",
        markdown_table(rows),
        "",
        "## Scenarios",
        "",
    ]
    return "\n".join(head) + details(rows)


def print_table(rows: list[dict[str, Any]]) -> None:
    table = [list(COLUMNS), *(cells(r) for r in rows)]
    widths = [max(len(r[i]) for r in table) for i in range(len(COLUMNS) - 1)]
    for r in table:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=False)) + "  " + r[-1])

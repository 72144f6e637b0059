"""What a subscriber waits for its frame, beside the wire's limit (``--only latency``).

Below saturation the relay keeps up with its source, but a subscriber's frame goes out
only after the renders that come before it: the latency a user sees is that wait plus the
wire's. This scenario measures it the way a user would check it:

- the source is ``relay simulate`` in a process of its own (120 Hz, 59 bones, binary),
  one for the whole scenario; every target connects to it afresh at each point;
- the mix (:data:`USER_MIX`) is what users ask for: json and msgpack in two contracts,
  full and filtered, ``format=binary`` and ``format=text``; subscriber ``i`` takes
  variant ``i % 12``;
- the targets: ``relay`` (``relay serve``), ``wirelimit-c`` (the C wire limit writing,
  per variant, the bytes the relay sent that variant: :mod:`benchmarks.templates` learns
  them from a relay on the same source before the first point), and, as information,
  ``relay-first`` (``RELAY_RENDER_ORDER=first``: every variant rendered before the first
  write) and, with ``$RELAY_BENCH_BASELINE`` set, ``relay-baseline`` (an earlier commit's
  relay in its own checkout);
- N = 250, 500 and 1,000; at each N the targets take turns (A B C A B C ...) for 3
  rounds of a 20 s window each (``--quick``: N of 12 and 24, one round of 2 s);
- per target and N, the medians over the rounds of: the JSON subscribers' latency p50 and
  p99 (from the relay's ``t`` stamp, by the load generator's clock: ``by_format.json``),
  every stamped message's p99, delivered, and CPU per message of the target's process and
  of the whole machine. Text and binary (the simulator writes no stamp in the frame)
  are counted, with no latency.

The verdicts (:func:`verdicts`): JSON p99 within 1.5x the limit's at 250 and 500 and
within 1.2x at 1,000; capacity (p99 <= 8.3 ms, >= 99.9% delivered, everyone connected)
equal to the limit's; CPU per message at the smallest N within 2x the limit's.
"""

from __future__ import annotations

import select
import statistics
import subprocess
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from benchmarks import fanout, templates
from benchmarks.fanout import Endpoints, Feeder, Point, Target

USER_MIX = (
    "format=json&coords=native",
    "format=json&coords=unity",
    "format=json&coords=native&bones=body&fields=position,quaternion",
    "format=json&coords=unity&bones=body&fields=position,quaternion",
    "format=json&coords=unity&bones=body",
    "format=msgpack&coords=native",
    "format=msgpack&coords=unity",
    "format=msgpack&coords=native&bones=body&fields=position,quaternion",
    "format=msgpack&coords=unity&bones=body&fields=position,quaternion",
    "format=msgpack&coords=native&fields=quaternion",
    "format=binary",
    "format=text",
)
"""12 distinct variants: json and msgpack, each native and unity, full and with bone and
field filters (``bones=body&fields=position,quaternion``), one more of each with a bone
filter or a field filter alone; native binary; text."""
NS = (250, 500, 1000)
QUICK_NS = (12, 24)
WINDOW = 20.0
WARMUP = 2.0
GRACE = 1.0
REPEATS = 3
TARGETS = ("relay", "wirelimit-c", "relay-first", "relay-baseline")
LIMIT = "wirelimit-c"
RENDER_ORDER = "RELAY_RENDER_ORDER"
P99_BOUNDS = {250: 1.5, 500: 1.5, 1000: 1.2}
"""JSON p99 against the limit's, by N (another N: 1.5x)."""
CPU_BOUND = 2.0
BYTES_BOUND = 0.02
"""The wire limit's mean message per variant within this fraction of the relay's."""


def start_sim(rate: float = 120.0, bones: int = 59, timeout: float = 30.0) -> Feeder:
    """``relay simulate`` on a free port of 127.0.0.1, ready for clients."""
    proc = subprocess.Popen(
        [fanout.PY, "-m", "relay", "simulate", "--listen", "127.0.0.1:0", "--rate", str(rate),
         "--bones", str(bones)],
        cwd=fanout.ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    line = proc.stdout.readline().decode(errors="replace").strip() if ready else ""
    if not line.startswith("listening on tcp://"):
        fanout.stop(proc)
        raise RuntimeError(f"relay simulate did not start: {line or 'no output'}")
    port = int(line.rsplit(":", 1)[1])
    fanout.wait_port(port, proc)
    return Feeder(proc, port)


def loadavg() -> list[float]:
    """The machine's load averages over 1, 5 and 15 minutes (other work on the cores
    moves every figure: the run keeps them beside its points)."""
    try:
        with open("/proc/loadavg") as f:
            return [float(v) for v in f.read().split()[:3]]
    except (OSError, ValueError):
        return []


def learn_templates(
    relay: Target, sim: Feeder, variants: Sequence[str]
) -> tuple[dict[str, templates.Template], dict[str, str]]:
    """Each variant's template from a relay on ``sim`` (a fresh process), and the
    variants it refused (variant -> why)."""
    ep = Endpoints(fanout.free_port(), fanout.free_port(), fanout.free_port())
    fanout.WORK.mkdir(parents=True, exist_ok=True)
    with (fanout.WORK / f"{relay.name}.log").open("ab") as log:
        proc = relay.start(sim.port, ep, log)
        try:
            fanout.wait_port(ep.ws, proc)
            time.sleep(0.5)  # frames flowing
            learned: dict[str, templates.Template] = {}
            refused: dict[str, str] = {}
            for v in variants:
                try:
                    learned.update(templates.learn(f"ws://127.0.0.1:{ep.ws}/stream", [v]))
                except templates.TemplateError as exc:
                    refused[v] = str(exc)
            return learned, refused
        finally:
            fanout.stop(proc)


def wirelimit_target(manifest: Path) -> Target | None:
    """The C wire limit writing the variants of ``manifest`` (None: it does not compile)."""
    from benchmarks.wirelimit import build_c

    exe = build_c(fanout.WORK / "build")
    if exe is None:
        return None

    def command(feeder: int, ep: Endpoints) -> list[str]:
        return [str(exe), str(feeder), str(ep.ws), str(ep.tcp_negotiated), "-",
                "--variants", str(manifest)]  # fmt: skip

    return Target(LIMIT, command, ("ws",))


def make_targets(
    names: Sequence[str],
    relay: Target,
    learned: Mapping[str, templates.Template],
    notes: list[str],
) -> dict[str, Target]:
    """The targets named (of :data:`TARGETS`), the wire limit writing ``learned``."""
    targets: dict[str, Target] = {}
    for name in names:
        if name == "relay":
            targets[name] = relay
        elif name == "relay-first":
            targets[name] = Target(name, fanout.relay_command, ("ws",), {RENDER_ORDER: "first"})
        elif name == "relay-baseline":  # only with $RELAY_BENCH_BASELINE
            baseline = fanout.baseline_target()
            if baseline is not None:
                targets[name] = baseline
        elif name == LIMIT:
            limit = wirelimit_target(templates.write_manifest(learned, fanout.WORK / "build"))
            if limit is None:
                notes.append(f"latency: {LIMIT} not measured: wirelimit.c did not compile")
            else:
                targets[name] = limit
        else:
            raise ValueError(f"unknown latency target {name!r}: {', '.join(TARGETS)}")
    return targets


def json_figure(result: Mapping[str, Any], key: str) -> float | None:
    """A JSON subscribers' figure of one run (``p50_ms``, ``p99_ms``, ...)."""
    value = ((result.get("by_format") or {}).get("json") or {}).get(key)
    return None if value is None else float(value)


def _median(values: Sequence[float | None], nd: int = 3) -> float | None:
    got = [v for v in values if v is not None]
    return round(statistics.median(got), nd) if got else None


def aggregate(target: str, n: int, tries: Sequence[Point]) -> dict[str, Any]:
    """One target at one N: the medians over its rounds, and each round's figures."""
    good = [p.result for p in tries if "error" not in p.result]

    def each(fn: Callable[[Mapping[str, Any]], Any]) -> list[Any]:
        return [fn(r) for r in good]

    row: dict[str, Any] = {
        "target": target,
        "n": n,
        "rounds": len(tries),
        "json_p50_ms": _median(each(lambda r: json_figure(r, "p50_ms"))),
        "json_p99_ms": _median(each(lambda r: json_figure(r, "p99_ms"))),
        "p99_ms": _median(each(lambda r: r.get("p99_ms"))),
        "delivered": _median(each(lambda r: r.get("delivered")), 5),
        "connected": min(each(lambda r: r.get("connected") or 0), default=0),
        "us_per_msg": _median(each(lambda r: r.get("target_us_per_msg")), 2),
        "machine_us_per_msg": _median(each(lambda r: r.get("machine_us_per_msg")), 2),
        "source_hz": _median(each(lambda r: r.get("source_hz")), 1),
        "loadgen": next((r.get("loadgen") for r in good), None),
        "json_p99_each": each(lambda r: json_figure(r, "p99_ms")),
        "delivered_each": each(lambda r: r.get("delivered")),
        "us_per_msg_each": each(lambda r: r.get("target_us_per_msg")),
        "errors": [p.result["error"] for p in tries if "error" in p.result],
    }
    sizes: dict[str, list[float]] = {}
    delivered: dict[str, list[float]] = {}
    for r in good:
        for v in r.get("variants") or []:
            if v.get("mean_bytes"):
                sizes.setdefault(v["variant"], []).append(float(v["mean_bytes"]))
            if v.get("delivered") is not None:
                delivered.setdefault(v["variant"], []).append(float(v["delivered"]))
    row["mean_bytes"] = {k: round(statistics.median(v)) for k, v in sizes.items()}
    row["variant_delivered_max"] = {k: max(v) for k, v in delivered.items()}
    p99, dlv = row["p99_ms"], row["delivered"]
    row["ok"] = bool(
        not row["errors"]
        and p99 is not None
        and dlv is not None
        and p99 <= fanout.P99_BOUND_MS
        and dlv >= fanout.DELIVERED_BOUND
        and row["connected"] == n
    )
    return row


def capacity(rows: Sequence[Mapping[str, Any]], target: str) -> int:
    ok = [int(r["n"]) for r in rows if r["target"] == target and r["ok"]]
    return max(ok, default=0)


def _row(rows: Sequence[Mapping[str, Any]], target: str, n: int) -> Mapping[str, Any] | None:
    return next((r for r in rows if r["target"] == target and r["n"] == n), None)


def verdicts(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The issue's latency targets on the user mix, and information beside them."""
    out: list[dict[str, Any]] = []

    def add(name: str, measured: str, met: bool | None) -> None:
        out.append({"target": f"latency: {name}", "measured": measured, "met": met})

    ns = sorted({int(r["n"]) for r in rows})
    for n in ns:
        r, lim = _row(rows, "relay", n), _row(rows, LIMIT, n)
        if r is None or lim is None:
            continue
        bound = P99_BOUNDS.get(n, 1.5)
        rp, lp = r["json_p99_ms"], lim["json_p99_ms"]
        if rp is not None and lp:
            add(
                f"JSON p99 at {n} within {bound}x the wire limit's",
                f"{rp} vs {lp} ms = {rp / lp:.2f}x",
                rp <= bound * lp,
            )
        first = _row(rows, "relay-first", n)
        fp = first["json_p99_ms"] if first else None
        if fp is not None and rp is not None and lp:
            add(
                f"JSON p99 at {n} with RELAY_RENDER_ORDER=first (information)",
                f"{fp} ms = {fp / lp:.2f}x the limit's (the relay: {rp} ms)",
                None,
            )
    if any(r["target"] == "relay" for r in rows) and any(r["target"] == LIMIT for r in rows):
        rc, lc = capacity(rows, "relay"), capacity(rows, LIMIT)
        add(
            f"capacity equal to the wire limit's (N of {', '.join(map(str, ns))})",
            f"relay {rc} vs {LIMIT} {lc}",
            rc >= lc,
        )
    if ns:
        n = ns[0]
        r, lim = _row(rows, "relay", n), _row(rows, LIMIT, n)
        if r is not None and lim is not None and r["us_per_msg"] and lim["us_per_msg"]:
            ratio = r["us_per_msg"] / lim["us_per_msg"]
            add(
                f"CPU per message at {n} within {CPU_BOUND:g}x the limit's",
                f"{r['us_per_msg']} vs {lim['us_per_msg']} us = {ratio:.2f}x",
                ratio <= CPU_BOUND,
            )
            rm, lm = r["machine_us_per_msg"], lim["machine_us_per_msg"]
            if rm and lm:
                add(
                    f"the whole machine's CPU per message at {n} (information)",
                    f"{rm} vs {lm} us = {rm / lm:.2f}x",
                    None,
                )
    over = [
        (r["target"], r["n"], v, d)
        for r in rows
        for v, d in (r.get("variant_delivered_max") or {}).items()
        if d > 1.0
    ]
    if any(r.get("variant_delivered_max") for r in rows):
        add(
            "no message counted twice (every variant's delivered at most 100%)",
            "; ".join(f"{t} at {n}: {v} {100 * d:.2f}%" for t, n, v, d in over) or "none over",
            not over,
        )
    worst = bytes_check(rows)
    if worst is not None:
        variant, ratio = worst
        add(
            f"the wire limit writes the relay's bytes (mean message per variant within "
            f"{100 * BYTES_BOUND:g}%)",
            f"largest difference {100 * abs(ratio - 1):.2f}% ({variant})",
            abs(ratio - 1) <= BYTES_BOUND,
        )
    return out


def bytes_check(rows: Sequence[Mapping[str, Any]]) -> tuple[str, float] | None:
    """The variant whose mean message size differs most between the limit and the
    relay (limit / relay), over every N both measured."""
    worst: tuple[str, float] | None = None
    for r in rows:
        if r["target"] != "relay":
            continue
        lim = _row(rows, LIMIT, int(r["n"]))
        if lim is None:
            continue
        for variant, size in r["mean_bytes"].items():
            other = lim["mean_bytes"].get(variant)
            if not other or not size:
                continue
            ratio = other / size
            if worst is None or abs(ratio - 1) > abs(worst[1] - 1):
                worst = (variant, ratio)
    return worst


def run(
    *,
    quick: bool = False,
    ns: Sequence[int] | None = None,
    window: float | None = None,
    warmup: float | None = None,
    grace: float = GRACE,
    repeats: int | None = None,
    names: Sequence[str] = TARGETS,
    log: Callable[[str], None] = fanout.log,
) -> dict[str, Any]:
    """The scenario: ``{"mix", "ns", "window_s", "rounds", "rows", "targets", "notes",
    "templates"}`` (``rows``: :func:`aggregate` of every target and N, in turn order)."""
    ns = tuple(ns or (QUICK_NS if quick else NS))
    window = window or (2.0 if quick else WINDOW)
    warmup = warmup or (1.0 if quick else WARMUP)
    rounds = repeats or (1 if quick else REPEATS)
    notes: list[str] = []
    out: dict[str, Any] = {"ns": list(ns), "window_s": window, "rounds": rounds, "notes": notes}
    load: dict[str, list[float]] = {"start": loadavg()}
    out["loadavg"] = load
    fanout.prepare()
    relay = Target("relay", fanout.relay_command, ("ws",))
    sim = start_sim()
    try:
        learned, refused = learn_templates(relay, sim, USER_MIX)
        for v, why in refused.items():
            notes.append(f"latency: {v} left out, for every target: {why}")
        mix = tuple(v for v in USER_MIX if v in learned)
        out["mix"] = list(mix)
        out["templates"] = {
            q: {"bytes": t.size, "t": t.t_kind, "seq": t.seq_kind} for q, t in learned.items()
        }
        targets = make_targets(names, relay, learned, notes)
        tries: dict[tuple[str, int], list[Point]] = {}
        for n in ns:
            load[f"N={n}"] = loadavg()
            for k in range(rounds):
                for name, target in targets.items():
                    p = Point("latency", name, "ws", mix, n)
                    log(f"  latency        {name:<13} ws  N={n:<5} ({k + 1}/{rounds}) ...")
                    fanout.measure(target, sim, p, warmup=warmup, window=window, grace=grace)
                    log(f"    -> JSON p99 {json_figure(p.result, 'p99_ms')} ms; {fanout.short(p)}")
                    tries.setdefault((name, n), []).append(p)
        rows = [aggregate(name, n, ps) for (name, n), ps in tries.items()]
    finally:
        fanout.stop(sim.proc)
    load["end"] = loadavg()
    out["rows"] = rows
    out["targets"] = verdicts(rows)
    out["capacity"] = {name: capacity(rows, name) for name in targets}
    return out


def _cell(v: object, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def table_lines(result: Mapping[str, Any]) -> list[str]:
    """The latency table: one row per target and N, the limit's beside."""
    rows: list[Mapping[str, Any]] = result.get("rows") or []
    lines = [
        "| N | target | JSON p50 ms | JSON p99 ms | x limit's | p99 ms (stamped) | delivered "
        "| us/msg | x limit's | machine us/msg | JSON p99 of each round | ok |",
        "|---" * 12 + "|",
    ]
    for r in sorted(rows, key=lambda r: (r["n"], TARGETS.index(r["target"])
                                         if r["target"] in TARGETS else 99)):  # fmt: skip
        lim = _row(rows, LIMIT, int(r["n"]))

        def x(key: str, r: Mapping[str, Any] = r, lim: Mapping[str, Any] | None = lim) -> str:
            a, b = r.get(key), (lim or {}).get(key)
            return f"{a / b:.2f}x" if a is not None and b else "-"

        dlv = r.get("delivered")
        each = " / ".join(_cell(v) for v in r.get("json_p99_each") or [])
        if r.get("errors"):
            each += f" ({len(r['errors'])} failed: {r['errors'][0]})"
        lines.append(
            f"| {r['n']} | {r['target']} | {_cell(r.get('json_p50_ms'))} | "
            f"{_cell(r.get('json_p99_ms'))} | {x('json_p99_ms')} | {_cell(r.get('p99_ms'))} | "
            f"{'-' if dlv is None else f'{100 * dlv:.2f}%'} | {_cell(r.get('us_per_msg'))} | "
            f"{x('us_per_msg')} | {_cell(r.get('machine_us_per_msg'))} | {each} | "
            f"{'yes' if r.get('ok') else 'no'} |"
        )
    return lines


def print_result(result: Mapping[str, Any]) -> None:
    mix = result.get("mix") or []
    print(
        f"\n## Latency on the user mix ({len(mix)} variants, WebSocket, 120 Hz from "
        f"`relay simulate`): medians of {result.get('rounds')} rounds of "
        f"{result.get('window_s')} s, taken in turns\n"
    )
    for line in table_lines(result):
        print(line)
    print("\nThe mix: " + ", ".join(f"`{v}`" for v in mix))
    load = result.get("loadavg") or {}
    if load:
        print(
            "\nThe machine's load average (1, 5, 15 min) as each N began: "
            + "; ".join(f"{k} {' '.join(map(str, v))}" for k, v in load.items())
        )


def micro_verdicts(
    micro: Sequence[Mapping[str, Any]], nats: Sequence[Mapping[str, Any]]
) -> list[dict[str, Any]]:
    """The issue's targets that the micro-benchmarks measure: every decoder's one frame
    per call beside 240 at once, ``format=text`` per frame (bench_codec's live rows), and
    the NATS hop's added p99 beside its bare nats-py reference (bench_nats)."""
    out: list[dict[str, Any]] = []
    for r in micro:
        name = str(r.get("benchmark", ""))
        if r.get("module") != "bench_codec" or not name.startswith("live: "):
            continue
        name = name.removeprefix("live: ")
        one = r.get("us_one_frame_per_call")
        if "x_batched" in r:
            batched = next((v for k, v in r.items() if k.startswith("us_batched_")), None)
            out.append({
                "target": f"decoder: one frame per call within {r.get('target_x')}x batched "
                f"({name})",
                "measured": f"{one} vs {batched} us per frame = {r['x_batched']}x",
                "met": r.get("meets_target"),
            })  # fmt: skip
        elif "target_us" in r:
            out.append({
                "target": f"format=text of a 59-bone frame at most {r['target_us']} us",
                "measured": f"{one} us ({r.get('bytes')} B)",
                "met": r.get("meets_target"),
            })  # fmt: skip
    hop = next((r for r in nats if r.get("path") == "added by the NATS hop (paired)"), None)
    ref = next((r for r in nats if str(r.get("path", "")).startswith("reference")), None)
    if hop is not None:
        beside = f"; a bare nats-py hop of the same size: p99 {ref['p99_ms']} ms" if ref else ""
        out.append({
            "target": f"NATS hop: added p99 <= {hop.get('target_p99_ms')} ms",
            "measured": f"p99 {hop.get('p99_ms')} ms (median of {hop.get('runs')} runs){beside}",
            "met": hop.get("met"),
        })  # fmt: skip
    return out

"""Codec throughput: binary decode (clean and with garbage), text decode, binary encode.

Fixtures are 59-bone frames with random values and unit quaternions (contacts after bone
21, as ``.calc`` files place them), fed in 64 KiB chunks as a socket read would deliver
them. Each figure is the median of several repeats on one core, in frames per second.

    python -m benchmarks.bench_codec          # full run
    python -m benchmarks.bench_codec --quick  # a short smoke run
"""

from __future__ import annotations

import statistics
import sys
import time
from collections.abc import Callable

import numpy as np

from relay.model import Frame, Tokens
from relay.protocol.binary import BinaryDecoder, encode_frame
from relay.protocol.text import TextDecoder, encode_text

CHUNK = 65536
TARGETS = {
    "binary decode, clean": 150_000.0,
    "binary decode, 5% garbage": 100_000.0,
}


def _frames(n_frames: int, n_bones: int = 59, seed: int = 1) -> list[Frame]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_frames):
        data = rng.normal(0.0, 1.0, size=(n_bones, 16)).astype(np.float32)
        q = rng.normal(size=(n_bones, 4))
        data[:, 6:10] = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)
        data.flags.writeable = False
        out.append(
            Frame(
                avatar=0,
                name="Avatar00",
                frame_index=i,
                data=data,
                contacts=(1.0, 0.0),
                tokens=Tokens.CALC,
                contact_placement="after-body",
            )
        )
    return out


def _garbage(rng: np.random.Generator, size: int) -> bytes:
    return rng.integers(0, 0xFF, size=size, dtype=np.uint8).tobytes()  # no 0xFF bytes


def _time(fn: Callable[[], int], repeats: int) -> tuple[float, float, int]:
    """Median frames per second over ``repeats`` runs: by wall clock and by this
    process's CPU time (the machine is shared; CPU time leaves out time spent waiting
    for a core)."""
    wall = []
    cpu = []
    count = 0
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        count = fn()
        c1, t1 = time.process_time(), time.perf_counter()
        wall.append(count / (t1 - t0))
        cpu.append(count / max(c1 - c0, 1e-9))
    return statistics.median(wall), statistics.median(cpu), count


def _decode(
    factory: Callable[[], BinaryDecoder | TextDecoder], stream: bytes
) -> Callable[[], int]:
    chunks = [stream[i : i + CHUNK] for i in range(0, len(stream), CHUNK)]

    def go() -> int:
        dec = factory()
        got = 0
        for c in chunks:
            dec.receive_data(c)
            got += len(dec.events_received())
        dec.receive_eof()
        got += len(dec.events_received())
        return int(dec.stats()["frames"])  # type: ignore[call-overload]

    return go


def run(quick: bool = False) -> list[dict[str, object]]:
    n = 2_000 if quick else 20_000
    repeats = 3 if quick else 7
    frames = _frames(n)
    raws = [encode_frame(f) for f in frames]
    clean = b"".join(raws)
    rng = np.random.default_rng(2)
    dirty = b"".join(
        (_garbage(rng, int(rng.integers(10, 200))) if rng.random() < 0.05 else b"") + r
        for r in raws
    )
    texts = b"".join(encode_text(f) for f in frames[: n // 10])

    rows: list[dict[str, object]] = []

    def row(name: str, fn: Callable[[], int], expect: int) -> None:
        rate, cpu_rate, count = _time(fn, repeats)
        if count != expect:
            raise AssertionError(f"{name}: {count} frames, expected {expect}")
        target = TARGETS.get(name)
        rows.append(
            {
                "benchmark": name,
                "frames": count,
                "fps_median": round(rate),
                "fps_cpu_median": round(cpu_rate),
                "us_per_frame": round(1e6 / rate, 2),
                "target_fps": target,
                "meets_target": None if target is None else rate >= target,
            }
        )

    row("binary decode, clean", _decode(BinaryDecoder, clean), n)
    row("binary decode, 5% garbage", _decode(BinaryDecoder, dirty), n)
    row("text decode", _decode(TextDecoder, texts), n // 10)

    def encode() -> int:
        for f in frames:
            encode_frame(f)
        return len(frames)

    row("binary encode", encode, n)

    def encode_txt() -> int:
        for f in frames[: n // 10]:
            encode_text(f)
        return n // 10

    row("text encode", encode_txt, n // 10)
    return rows


def main() -> None:
    quick = "--quick" in sys.argv[1:]
    rows = run(quick=quick)
    print(
        f"{'benchmark':28} {'frames':>7} {'fps (wall)':>11} {'fps (cpu)':>10} "
        f"{'us/frame':>9} {'target':>9}"
    )
    for r in rows:
        target = r["target_fps"]
        mark = "" if target is None else ("  ok" if r["meets_target"] else "  MISSED")
        t = "-" if target is None else f"{target:,.0f}"
        print(
            f"{r['benchmark']:28} {r['frames']:>7} {r['fps_median']:>11,} "
            f"{r['fps_cpu_median']:>10,} {r['us_per_frame']:>9} {t:>9}{mark}"
        )
    print(f"medians of {'3' if quick else '7'} repeats; 59-bone frames, {CHUNK}-byte reads")


if __name__ == "__main__":
    main()

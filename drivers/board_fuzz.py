"""Fuzz run of the host decoder: fresh mutated streams, accepted corrupted frames against CRC-16's prediction.

    python -m pbhw.drivers.board_fuzz --streams 1000000 [--seed S] [--workers N] [--json PATH]

Each stream is 1..6 valid board frames (SAMPLE, LED_EDGE, STATUS, LOG; random sequence numbers
and payloads with possible values), mutated 1..4 times (a flipped bit, a replaced, lost or
inserted byte: the mutations of ``tests/drivers/test_board_protocol.py``), and fed to
:class:`~pbhw.drivers.board_protocol.StreamParser` in two pieces cut at a random point. Inputs are
fresh: the seed is drawn from the OS unless given, and printed.

Every delimited chunk that decodes to 6..70 bytes and is not an original frame reaches the CRC
check corrupted. It is *inside the guarantee* when, against an original frame of the same length,
the difference is one the CRC always detects (1..3 or an odd number of flipped bits, a burst of
at most 16 bits inside version..payload, or a change of the CRC field only:
``firmware/PROTOCOL.md``, "Error detection"); such a chunk must never pass. Every other one passes
a 16-bit CRC with probability 2^-16, so CRC-16 predicts ``n / 65536`` passes; of those, the ones
whose version, length per type and values are also right are delivered, so the predicted number
of accepted corrupted frames is (chunks beyond the guarantee that would pass the later checks) /
65536. The table prints each prediction beside the count observed, with a 95 % interval of the
observed count (Poisson). A command, not a test: a million streams take several minutes.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import random
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from pbhw.drivers import board_protocol as bp

TYPES = (bp.MsgType.SAMPLE, bp.MsgType.LED_EDGE, bp.MsgType.STATUS, bp.MsgType.LOG)
CRC_PASS_P = 2.0**-16


@dataclass
class Tally:
    """Counts of one fuzz run (or one worker's share)."""

    streams: int = 0
    mutations: int = 0
    frames_sent: int = 0
    originals_delivered: int = 0
    chunks: int = 0
    corrupted_at_crc: int = 0  # corrupted chunks that decoded to 6..70 bytes
    inside_guarantee: int = 0
    inside_guarantee_passed_crc: int = 0  # must stay 0
    beyond_guarantee: int = 0
    beyond_would_pass_later_checks: int = 0  # version, length and values right
    crc_passed: int = 0  # corrupted chunks beyond the guarantee that passed the CRC
    accepted_corrupted: int = 0  # delivered by the parser and not an original frame
    accepted_by_type: dict[str, int] | None = None

    def add(self, other: Tally) -> None:
        for f in fields(self):
            if f.name == "accepted_by_type":
                mine = self.accepted_by_type or {}
                for k, v in (other.accepted_by_type or {}).items():
                    mine[k] = mine.get(k, 0) + v
                self.accepted_by_type = mine
            else:
                setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))


def _possible_payload(rng: random.Random, t: int) -> bytes:
    n = bp.payload_len(t)
    if n is None:
        n = rng.randint(1, bp.MAX_PAYLOAD)
    p = bytearray(rng.choice((0, rng.randrange(256))) for _ in range(n))
    if t == bp.MsgType.SAMPLE:
        for i in (8, 10, 12):
            p[i : i + 2] = rng.randint(0, bp.ADC_COUNTS_MAX).to_bytes(2, "little")
        p[14] &= 1
    elif t == bp.MsgType.LED_EDGE:
        p[8] &= 1
    return bytes(p)


def _guaranteed(diff: int, nbits: int) -> bool:
    """True if the XOR ``diff`` of two equal-length decoded frames (big-endian int of ``nbits``
    bits: the CRC field is its low 16 bits) is an error CRC-16 always detects."""
    w = diff.bit_count()
    if w <= 3 or w % 2 == 1:
        return True
    if diff < 1 << 16:  # the CRC field only
        return True
    low = (diff & -diff).bit_length() - 1
    return low >= 16 and diff.bit_length() - low <= 16  # a burst of <= 16 bits inside version..payload


def _later_checks_pass(raw: bytes) -> bool:
    """Whether a decoded chunk has the version, the payload length of its type and possible values."""
    if raw[0] != bp.PROTOCOL_VERSION:
        return False
    t, payload = raw[1], raw[bp.HEADER_LEN : -bp.CRC_LEN]
    want = bp.payload_len(t)
    if t == bp.MsgType.LOG:
        if not payload:
            return False
    elif want is not None and len(payload) != want:
        return False
    return bp.check_values(t, payload)


def _classify(chunk: bytes, originals: dict[bytes, None], by_len: dict[int, list[int]], tally: Tally) -> None:
    tally.chunks += 1
    if len(chunk) > bp.MAX_ENCODED:
        return
    try:
        raw = bp.cobs_decode(chunk)
    except ValueError:
        return
    if not bp.MIN_RAW <= len(raw) <= bp.MAX_RAW or raw in originals:
        return
    tally.corrupted_at_crc += 1
    passes = bp.crc16(raw[: -bp.CRC_LEN]) == raw[-2] | (raw[-1] << 8)
    x, nbits = int.from_bytes(raw, "big"), 8 * len(raw)
    if any(_guaranteed(x ^ o, nbits) for o in by_len.get(len(raw), ())):
        tally.inside_guarantee += 1
        tally.inside_guarantee_passed_crc += passes
        return
    tally.beyond_guarantee += 1
    tally.beyond_would_pass_later_checks += _later_checks_pass(raw)
    tally.crc_passed += passes


def mutate(clean: bytes, rng: random.Random, max_mutations: int = 4) -> tuple[bytearray, int]:
    """``clean`` with 1..``max_mutations`` random mutations (a bit flipped, a byte replaced, lost
    or inserted); returns the stream and how many were made (fewer if the stream ran out)."""
    stream = bytearray(clean)
    made = 0
    for _ in range(rng.randint(1, max_mutations)):
        if not stream:
            break
        made += 1
        op, i = rng.randrange(4), rng.randrange(len(stream))
        if op == 0:
            stream[i] ^= 1 << rng.randrange(8)
        elif op == 1:
            stream[i] = rng.randrange(256)
        elif op == 2:
            del stream[i]
        else:
            stream.insert(i, rng.randrange(256))
    return stream, made


def run_streams(seed: int, n: int) -> Tally:
    """Fuzz ``n`` fresh streams from ``seed``; returns the tally."""
    rng = random.Random(seed)
    tally = Tally(accepted_by_type={})
    for _ in range(n):
        frames = []
        for _k in range(rng.randint(1, 6)):
            t = rng.choice(TYPES)
            frames.append((int(t), rng.randrange(1 << 16), _possible_payload(rng, t)))
        wires = [bp.encode_frame(t, s, p) for t, s, p in frames]
        raws = {bp.cobs_decode(w[1:-1]): None for w in wires}
        by_len: dict[int, list[int]] = {}
        for r in raws:
            by_len.setdefault(len(r), []).append(int.from_bytes(r, "big"))
        stream, mutations = mutate(b"".join(wires), rng)
        tally.mutations += mutations
        data = bytes(stream)
        for chunk in data.split(b"\x00"):
            if chunk:
                _classify(chunk, raws, by_len, tally)
        p = bp.StreamParser()
        cut = rng.randrange(len(data) + 1)
        sent = set(frames)
        for f in p.feed(data[:cut]) + p.feed(data[cut:]):
            if (f.type, f.seq, f.payload) in sent:
                tally.originals_delivered += 1
            else:
                tally.accepted_corrupted += 1
                name = bp.MsgType(f.type).name if f.type in bp.MsgType._value2member_map_ else f"0x{f.type:02x}"
                assert tally.accepted_by_type is not None
                tally.accepted_by_type[name] = tally.accepted_by_type.get(name, 0) + 1
        tally.streams += 1
        tally.frames_sent += len(frames)
    return tally


def _worker(args: tuple[int, int]) -> Tally:
    return run_streams(*args)


def poisson_interval(k: int, z: float = 1.96) -> tuple[float, float]:
    """Approximate 95 % interval of a Poisson mean given ``k`` observed events (Wilson-Hilferty)."""
    lo = 0.0 if k == 0 else k * (1 - 1 / (9 * k) - z / (3 * math.sqrt(k))) ** 3
    k1 = k + 1
    hi = k1 * (1 - 1 / (9 * k1) + z / (3 * math.sqrt(k1))) ** 3
    return lo, hi


def table(t: Tally) -> str:
    """The printed result table."""
    rows = [
        ("streams (fresh, mutated 1..4 times)", f"{t.streams:,}", ""),
        ("mutations", f"{t.mutations:,}", ""),
        ("frames sent / originals delivered", f"{t.frames_sent:,} / {t.originals_delivered:,}", ""),
        ("corrupted chunks reaching the CRC check", f"{t.corrupted_at_crc:,}", ""),
        ("  inside the CRC's guarantee", f"{t.inside_guarantee:,}", ""),
        ("    of those passing the CRC", f"{t.inside_guarantee_passed_crc:,}", "0 (guaranteed)"),
        ("  beyond the guarantee", f"{t.beyond_guarantee:,}", ""),
    ]
    lo, hi = poisson_interval(t.crc_passed)
    rows.append(("    passing the CRC", f"{t.crc_passed:,} (95 %: {lo:.1f}-{hi:.1f})",
                 f"{t.beyond_guarantee * CRC_PASS_P:.1f} (n / 65536)"))
    lo, hi = poisson_interval(t.accepted_corrupted)
    rows.append(("corrupted frames accepted (delivered)", f"{t.accepted_corrupted:,} (95 %: {lo:.1f}-{hi:.1f})",
                 f"{t.beyond_would_pass_later_checks * CRC_PASS_P:.2f} ({t.beyond_would_pass_later_checks:,} / 65536)"))
    per = t.accepted_corrupted / t.streams if t.streams else 0.0
    per_pred = t.beyond_would_pass_later_checks * CRC_PASS_P / max(t.streams, 1)
    rows.append(("  per stream", f"{per:.2e}", f"{per_pred:.2e}"))
    rows.append(("  by type", json.dumps(t.accepted_by_type or {}), ""))
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in [*rows, ("", "observed", "")])
    out = [f"{'':<{w0}}  {'observed':>{w1}}  CRC-16 predicts", "-" * (w0 + w1 + 20)]
    out += [f"{a:<{w0}}  {b:>{w1}}  {c}" for a, b, c in rows]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m pbhw.drivers.board_fuzz",
        description="Fuzz the sensor-board stream decoder with fresh mutated streams and print the corrupted "
        "frames it accepts beside the rate CRC-16 predicts for those mutations.",
    )
    ap.add_argument("--streams", type=int, default=1_000_000, help="number of mutated streams (default 1,000,000)")
    ap.add_argument("--seed", type=int, default=None, help="seed (default: drawn from the OS, printed)")
    ap.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    ap.add_argument("--json", type=Path, default=None, help="also write the counts as JSON here")
    a = ap.parse_args(argv)
    if a.streams < 1:
        ap.error(f"--streams must be >= 1, got {a.streams}")
    if a.workers < 1:
        ap.error(f"--workers must be >= 1, got {a.workers}")
    seed = a.seed if a.seed is not None else int.from_bytes(os.urandom(8), "little")
    print(f"seed {seed}, {a.streams:,} streams, {a.workers} worker(s)", file=sys.stderr)
    batch = 20_000
    jobs = [(seed * 1_000_003 + i, min(batch, a.streams - i * batch)) for i in range((a.streams + batch - 1) // batch)]
    total = Tally(accepted_by_type={})
    t0 = time.monotonic()
    with multiprocessing.Pool(a.workers) if a.workers > 1 else _Inline() as pool:
        for k, part in enumerate(pool.imap_unordered(_worker, jobs), 1):
            total.add(part)
            el = time.monotonic() - t0
            print(
                f"  {total.streams:,}/{a.streams:,} streams, {total.accepted_corrupted} corrupted accepted, "
                f"{el:.0f} s elapsed, {el / k * (len(jobs) - k):.0f} s left",
                file=sys.stderr, flush=True,
            )
    print(table(total))
    print(f"seed {seed}; {time.monotonic() - t0:.0f} s")
    if a.json:
        a.json.write_text(json.dumps({"seed": seed, **asdict(total)}, indent=2) + "\n")
    return 1 if total.inside_guarantee_passed_crc else 0


class _Inline:
    """A one-process stand-in for multiprocessing.Pool."""

    def __enter__(self) -> _Inline:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def imap_unordered(self, fn: Callable[[tuple[int, int]], Tally], jobs: list[tuple[int, int]]) -> Iterator[Tally]:
        return map(fn, jobs)


if __name__ == "__main__":
    raise SystemExit(main())

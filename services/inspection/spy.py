"""``nsres spy [KEYEXPR]``: watch the nsres traffic on the bus, one readable line per message.

Each publication is printed as ``time key size Type field=value ...`` (arrays as
dtype[shape]#digest, see :func:`common.wire.describe`); a payload that is not a valid nsres
message prints ``undecodable: <reason>`` instead, never an exception.  Liveliness tokens
(who is alive) appear as ``liveliness: alive`` / ``liveliness: gone``.  ``--rates`` adds a
table of per-key message rates and bytes/s every ``--interval`` seconds.

Queries (claims, novelty, archive adds) are not publications, so a spy does not see them;
their effects show up in Results, Status and the archive size (``nsres status``).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import queue
import signal
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Final, TextIO

import zenoh

from common import bus, wire
from services.args import duration, integer

log = logging.getLogger("nsres.spy")

DEFAULT_KEYEXPR: Final = wire.all_keys()
"""What the spy watches unless told otherwise: every key of every run."""


# ---------------------------------------------------------------------------- formatting


def human_size(size: float) -> str:
    """432B, 18.4kB, 1.2MB: decimal units, three significant digits."""
    for unit in ("B", "kB", "MB", "GB"):
        if size < 1000 or unit == "GB":
            return f"{size:.0f}{unit}" if unit == "B" else f"{size:.3g}{unit}"
        size /= 1000
    raise AssertionError("unreachable")


def clock(when: float) -> str:
    """Local wall-clock time with milliseconds, e.g. 14:03:07.250."""
    return time.strftime("%H:%M:%S", time.localtime(when)) + f".{int(when % 1 * 1000):03d}"


def describe_sample(key: str, payload: bytes) -> str:
    """``size Type field=...`` for a valid message, ``size undecodable: reason`` otherwise."""
    size = human_size(len(payload))
    try:
        msg = wire.decode(payload)
        line = wire.describe(msg)
    except wire.WireError as exc:
        return f"{size} undecodable: {exc}"
    except Exception as exc:  # a spy never dies of a strange payload
        return f"{size} undecodable: {type(exc).__name__}: {exc}"
    return f"{size} {line}{wire.foreign_note(key, msg)}"


def sample_line(when: float, key: str, payload: bytes) -> str:
    """One output line for a publication."""
    return f"{clock(when)} {key} {describe_sample(key, payload)}"


def liveliness_line(when: float, key: str, alive: bool) -> str:
    """One output line for a liveliness token appearing or going away."""
    return f"{clock(when)} {key} liveliness: {'alive' if alive else 'gone'}"


@dataclass
class RateTable:
    """Messages and bytes per key since the last report."""

    since: float
    messages: Counter[str] = field(default_factory=Counter)
    nbytes: Counter[str] = field(default_factory=Counter)
    total_messages: int = 0

    def add(self, key: str, size: int) -> None:
        """Count one message of ``size`` bytes on ``key``."""
        self.messages[key] += 1
        self.nbytes[key] += size
        self.total_messages += 1

    def report(self, now: float) -> list[str]:
        """Rate lines for the period that ends at ``now``; starts a new period."""
        span = max(now - self.since, 1e-9)
        lines = [
            f"--- rates over {span:.1f} s: {sum(self.messages.values())} messages, "
            f"{human_size(sum(self.nbytes.values()))} on {len(self.messages)} keys ---"
        ]
        lines += [
            f"{self.messages[key] / span:9.1f} msg/s {human_size(self.nbytes[key] / span):>8}/s"
            f"  {key}"
            for key in sorted(self.messages)
        ]
        self.since = now
        self.messages.clear()
        self.nbytes.clear()
        return lines


# ---------------------------------------------------------------------------- the spy


@dataclass(frozen=True)
class SpySettings:
    """What to watch, what to print and when to stop."""

    keyexpr: str = DEFAULT_KEYEXPR
    """Key expression to subscribe to."""
    lines: bool = True
    """Print one line per message."""
    rates: bool = False
    """Print per-key rates every ``interval`` seconds and when stopping."""
    interval: float = 5.0
    """Seconds between rate tables."""
    liveliness: bool = True
    """Also report liveliness tokens appearing and going away."""
    count: int | None = None
    """Stop after this many messages (liveliness changes do not count)."""
    duration: float | None = None
    """Stop after this many seconds (including the wait for the router)."""


class Spy:
    """Subscribes, then prints what arrives from the main thread (zenoh's threads only queue)."""

    def __init__(self, settings: SpySettings, out: TextIO = sys.stdout) -> None:
        self.settings, self.out = settings, out
        self.inbox: queue.SimpleQueue[tuple[str, float, str, bytes | bool]] = queue.SimpleQueue()
        self.seen = 0

    def on_data(self, key: str, payload: bytes) -> None:
        """A publication (zenoh thread): queue it."""
        self.inbox.put(("data", time.time(), key, payload))

    def on_liveliness(self, key: str, alive: bool) -> None:
        """A liveliness change (zenoh thread): queue it."""
        self.inbox.put(("alive", time.time(), key, alive))

    def declare(self, observer: bus.ObserverBus) -> None:
        """Subscribe to the data and (if asked) the liveliness of the key expression."""
        liveliness = self.on_liveliness if self.settings.liveliness else None
        observer.watch(self.settings.keyexpr, self.on_data, liveliness)

    def emit(self, line: str) -> None:
        """Print one line now (flushed: the spy is often piped)."""
        print(line, file=self.out, flush=True)

    def loop(self, deadline: float | None) -> None:
        """Print until the count or the deadline is reached (monotonic clock)."""
        rates = RateTable(time.monotonic())
        next_report = rates.since + self.settings.interval
        try:
            while not self._enough():
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    break
                if self.settings.rates and now >= next_report:
                    self._print_rates(rates, now)
                    next_report = now + self.settings.interval
                wake = [now + 3600.0, next_report if self.settings.rates else now + 3600.0]
                wake += [] if deadline is None else [deadline]
                try:
                    item = self.inbox.get(timeout=max(min(wake) - now, 0.001))
                except queue.Empty:
                    continue
                self._handle(item, rates)
        finally:
            if self.settings.rates:
                self._print_rates(rates, time.monotonic())

    def _enough(self) -> bool:
        return self.settings.count is not None and self.seen >= self.settings.count

    def _handle(self, item: tuple[str, float, str, bytes | bool], rates: RateTable) -> None:
        kind, when, key, value = item
        if kind == "alive":
            if self.settings.lines:
                self.emit(liveliness_line(when, key, bool(value)))
            return
        assert isinstance(value, bytes)
        self.seen += 1
        rates.add(key, len(value))
        if self.settings.lines:
            self.emit(sample_line(when, key, value))

    def _print_rates(self, rates: RateTable, now: float) -> None:
        for line in rates.report(now):
            self.emit(line)


def main(conf: zenoh.Config, settings: SpySettings) -> int:
    """Open a session, subscribe and print until told to stop."""
    start = time.monotonic()
    deadline = None if settings.duration is None else start + settings.duration
    try:
        session = bus.open_bounded(conf, "spy", settings.duration)
    except bus.ConnectError as exc:
        print(f"nsres spy: {exc}", file=sys.stderr)
        return 1
    with session, bus.ObserverBus(session) as observer:
        spy = Spy(settings)
        try:
            spy.declare(observer)
        except bus.BusError as exc:  # e.g. an invalid key expression
            print(f"nsres spy: {exc}", file=sys.stderr)
            return 2
        log.info("spying on %s", settings.keyexpr)
        try:
            spy.loop(deadline)
        except KeyboardInterrupt:
            pass
        except BrokenPipeError:  # e.g. nsres spy | head
            with contextlib.suppress(OSError):
                sys.stdout = open("/dev/null", "w")  # noqa: SIM115 - silences the exit flush
    return 0


# ---------------------------------------------------------------------------- command line


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the spy's options (the zenoh options come from the CLI)."""
    parser.add_argument(
        "keyexpr",
        nargs="?",
        default=DEFAULT_KEYEXPR,
        help="key expression to watch (default: %(default)s; e.g. 'nsres/RUN/**')",
    )
    parser.add_argument("--rates", action="store_true", help="print per-key msg/s and bytes/s")
    parser.add_argument(
        "--interval", type=duration, default=5.0, help="seconds between rate tables"
    )
    parser.add_argument(
        "-q", "--quiet", action="store_true", help="no line per message (use with --rates)"
    )
    parser.add_argument(
        "--no-liveliness", action="store_true", help="do not show liveliness tokens"
    )
    parser.add_argument("--count", type=integer(1), help="stop after N messages")
    parser.add_argument(
        "--duration",
        type=duration,
        help="stop after S seconds (also bounds the wait for the router)",
    )


def run(args: argparse.Namespace) -> int:
    """Entry point of ``nsres spy``."""
    signal.signal(signal.SIGTERM, _interrupt)
    settings = SpySettings(
        keyexpr=args.keyexpr,
        lines=not args.quiet,
        rates=args.rates,
        interval=float(args.interval),
        liveliness=not args.no_liveliness,
        count=None if args.count is None else int(args.count),
        duration=None if args.duration is None else float(args.duration),
    )
    return main(bus.zenoh_config_from_args(args), settings)


def _interrupt(_signum: int, _frame: object) -> None:
    """SIGTERM stops the spy like Ctrl-C: print the last rates, close the session."""
    raise KeyboardInterrupt

"""What the robot-adapter's two backends and ``ibvs krc-emulator`` share.

* flags: :func:`add_controller_arguments` (the emulated controller: also the emulator's),
  :func:`add_rsi_arguments` (``--backend`` and the rsi-udp link), :func:`add_wait_arguments`
  (``--wait-for``), and the start of every controller process: :func:`controller_config`;
* the reply handoff from the Zenoh thread to the cycle loop: :class:`CorrectionStream` (is a
  correction the servo's?) and :class:`CorrectionInbox` (the first valid one per ipoc);
* :class:`Ring` (timing percentiles) and :class:`BusSide` (what either backend is on the bus);
* the process: :func:`install_named_stop_handlers`, :func:`shutdown_reason`,
  :func:`open_bus`, :func:`check_wait_args` and :func:`wait_for_services` (``--wait-for``),
  :func:`set_realtime_priority`, :func:`sleep_until`.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import socket
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.errors import ConfigError, UserError
from common.fusion import StateFilter
from common.krc import KrcConfig
from common.messages import Command, Reply, RobotCorrection, RobotState
from services._common import bus_config_from_args, install_signal_handlers, setup_logging
from services.bus import Bus, check_name

log = logging.getLogger("robot-adapter")
SERVICE = "robot-adapter"
COMMAND_KEY = "robot/command"
MODES = ("realtime", "lockstep")
BACKENDS = ("emulated", "rsi-udp")


# -- flags and config -------------------------------------------------------------------------

def add_rsi_arguments(group: argparse._ArgumentGroup) -> None:
    """``--backend`` and the flags of the rsi-udp backend (:mod:`services.rsi_adapter`)."""
    group.add_argument("--backend", choices=BACKENDS, default="emulated",
                       help="emulated: the controller in this process; rsi-udp: be the "
                            "sensor side of KUKA Ethernet RSI XML (default emulated)")
    group.add_argument("--rsi-listen", metavar="HOST:PORT", default=None,
                       help="rsi-udp: receive <Rob> packets here (the controller's "
                            "IP_NUMBER:PORT in its RSI Ethernet config)")
    group.add_argument("--rsi-peer", metavar="HOST[:PORT]", default=None,
                       help="rsi-udp: accept packets only from this controller address "
                            "(default: the first sender, until it falls silent)")
    group.add_argument("--rsi-reply-ms", type=float, default=8.0, metavar="MS",
                       help="realtime: answer this long after a packet arrived at the "
                            "latest, with a zero correction if the servo's is not in (default "
                            "8 of the 12 ms; lockstep waits --lockstep-timeout)")
    group.add_argument("--rsi-link-timeout", type=float, default=0.5, metavar="S",
                       help="rsi-udp: no packet for this long = link lost: a 'stopped' state "
                            "is published and the next packet starts a new session (default "
                            "0.5)")
    group.add_argument("--rsi-ipoc-step", type=int, default=1, metavar="N",
                       help="rsi-udp: the controller's IPOC increment per cycle (1 for the "
                            "emulator; a cabinet counting ms: its cycle in ms); the cell's "
                            "ipoc is IPOC // N")


def add_controller_arguments(group: argparse._ArgumentGroup) -> None:
    """The flags of the emulated controller (shared with ``ibvs krc-emulator``)."""
    group.add_argument("--mode", choices=MODES, default="realtime",
                       help="realtime: 12 ms on the wall clock; lockstep: simulated time, the "
                            "next cycle starts when this one's correction arrived")
    group.add_argument("--config", metavar="CELL.toml", default=None,
                       help="cell configuration; its [robot] table sets the controller")
    group.add_argument("--max-late", type=int, default=None, metavar="N",
                       help="stop when more than N cycles are late (default 100, as RSI)")
    group.add_argument("--start-pose", type=float, nargs=6, default=None,
                       metavar=("X", "Y", "Z", "A", "B", "C"),
                       help="start pose in mm and deg (default from the config)")
    group.add_argument("--seed", type=int, default=None, help="seed of the arm's noise")
    group.add_argument("--lockstep-timeout", type=float, default=2.0, metavar="S",
                       help="lockstep: wall-clock seconds to wait for a correction before "
                            "the cycle counts as late (default 2)")
    group.add_argument("--spin-ms", type=float, default=SPIN_MS, metavar="MS",
                       help="realtime: busy-wait this long before each cycle start, for a "
                            f"lower start jitter (default {SPIN_MS:g}: sleep to the start)")
    add_rt_priority_argument(group, "the cycle thread")


def add_rt_priority_argument(group: argparse._ActionsGroup, what: str) -> None:
    """``--rt-priority P``: SCHED_FIFO for ``what`` and the process's Zenoh threads."""
    group.add_argument("--rt-priority", type=int, default=0, metavar="P",
                       help=f"realtime: run {what} and this process's Zenoh threads under "
                            "SCHED_FIFO priority P (1-99; needs CAP_SYS_NICE; default 0 = "
                            "normal scheduling)")


def check_rt_priority(priority: int) -> None:
    """ConfigError unless ``--rt-priority`` is 0 (off) or 1..99."""
    if not 0 <= priority <= 99:
        raise ConfigError(f"--rt-priority {priority}: must be 0 (off) or 1..99")


SPIN_MS = 0.0
"""The emulated controller sleeps to each cycle's start. Spinning its last 1 ms (the default
before bc2d9f5) cost the adapter 0.058 cores more under SCHED_FIFO (0.151 against 0.093;
the spin never yields there) for a start lag of 17 / 185 us (p50 / p99) instead of
249 / 596 us, with 0 late cycles either way (docs/BENCHMARKS.md, cell load, rt50-spin0)."""


def add_wait_arguments(group: argparse._ArgumentGroup) -> None:
    """``--wait-for SERVICE`` (repeatable) and ``--wait-for-s S``: nothing lost at start-up."""
    group.add_argument("--wait-for", action="append", default=[], metavar="SERVICE",
                       help="before the first message, wait for this service's liveliness "
                            "token, e.g. recorder (repeatable)")
    group.add_argument("--wait-for-s", type=float, default=10.0, metavar="S",
                       help="wait at most this long for the --wait-for services, then start "
                            "anyway with a warning (default 10)")


def parse_host_port(text: str, flag: str, *, port_optional: bool = False
                    ) -> tuple[str, int | None]:
    """``"HOST:PORT"`` (IPv4 or name; ``[v6]:PORT``) -> ``(host, port)``; ConfigError else."""
    host, sep, port = text.rpartition(":")
    if not sep and port_optional:
        host, port = text, ""
    host = host.strip("[]")
    if not host or (port and not port.isdigit()) or (port and int(port) > 65535) or (
            not port and not port_optional):
        raise ConfigError(f"{flag} {text!r}: expected HOST:PORT, e.g. 127.0.0.1:49152")
    return host, int(port) if port else None


def resolve_host(host: str, flag: str) -> str:
    """The IP address of ``host`` as ``recvfrom`` reports senders; UserError if unknown."""
    try:
        return socket.getaddrinfo(host, None, type=socket.SOCK_DGRAM)[0][4][0]
    except OSError as exc:
        raise UserError(f"{flag} {host}: cannot resolve ({exc})") from None


def check_controller_args(args: argparse.Namespace, cfg: KrcConfig) -> None:
    """The timing flags of a controller loop, checked before it starts."""
    if not args.lockstep_timeout > 0:
        raise ConfigError(f"--lockstep-timeout {args.lockstep_timeout}: must be positive")
    if not 0 <= args.spin_ms < cfg.cycle_s * 1e3:
        raise ConfigError(f"--spin-ms {args.spin_ms}: must be 0 or more and less than the cycle")
    check_rt_priority(args.rt_priority)


def krc_config_from_args(args: argparse.Namespace) -> KrcConfig:
    """The controller's config: the cell config's ``robot`` section (as
    :func:`common.config.cell_config_from_mapping` resolves it), then the flags."""
    cfg = KrcConfig()
    if args.config:
        from common.config import cell_config_from_mapping  # only a --config run needs it

        try:
            data = tomllib.loads(Path(args.config).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise UserError(f"cannot read the cell config {args.config!r}: {exc}") from None
        cfg = cell_config_from_mapping(data).robot
    overrides = {"max_late": args.max_late, "seed": args.seed,
                 "start_pose_mm_deg": args.start_pose}
    return dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if v is not None})


def controller_config(args: argparse.Namespace) -> KrcConfig:
    """The start of a controller process's ``run``: logging on, the controller's config
    (cell config, then flags) built and its timing flags checked; ConfigError/UserError."""
    setup_logging(args.log_level)
    cfg = krc_config_from_args(args)
    check_controller_args(args, cfg)
    return cfg


# -- which corrections are the servo's, and the handoff to the cycle loop ---------------------

@dataclass
class CorrectionStream:
    """Which ``robot/correction`` messages continue the servo's stream (pure; no clock).

    The servo answers every state it takes once, in ipoc order, so its publisher ``seq``
    goes +1 per correction while the ipoc goes up at least as much (a state it skipped, or a
    correction lost, skips ipocs too): a correction is taken when
    ``1 <= seq - last_seq <= ipoc - last_ipoc`` (and ``seq - last_seq <= max_jump``).
    The seq half, with its resync rule, is :class:`common.fusion.StateFilter` run on
    ``(seq, seq)``: a restarted servo counts ``seq`` from 0 again, and after ``resync_after``
    refused corrections whose seqs follow each other (+1) that new stream is taken.
    Anything else (a second one for a cycle, a replay, another publisher's) is refused and
    counted in ``refused``.
    """

    seqs: StateFilter = field(default_factory=StateFilter)
    last_ipoc: int = 0
    refused: int = 0

    def accept(self, ipoc: int, seq: int) -> bool:
        """True when the correction ``(ipoc, seq)`` continues the stream being followed."""
        last = self.seqs.last
        # the seq going on further than the ipoc is not the servo's; it still counts towards
        # a resync, or one injected message that was taken (a future ipoc with the servo's
        # next seq) would lock the servo's own stream out for good
        plausible = last is None or ipoc - self.last_ipoc >= seq - last[1]
        if not self.seqs.accept(seq, seq, plausible):
            self.refused += 1
            return False
        self.last_ipoc = ipoc
        return True

    @property
    def resyncs(self) -> int:
        """How often a new stream (a restarted servo) was taken."""
        return self.seqs.resyncs


@dataclass(frozen=True)
class InboxEntry:
    """One correction in the inbox; ``winner``: the first of the servo's stream for its ipoc
    (the only kind that may be applied); the others are kept only to be judged (counted)."""

    ipoc: int
    rkorr_mm_deg: tuple[float, ...]
    received_at_s: float
    winner: bool


AHEAD_CYCLES = 1
"""A correction may come this many cycles before its state is published (the servo's
pipelined answer, :mod:`services.fusion_servo`); further ahead it cannot be an answer."""


class CorrectionInbox:
    """Thread-safe handoff of corrections from the Zenoh thread to the cycle loop.

    The first correction for an ipoc that continues the servo's stream
    (:class:`CorrectionStream`) wins; a later one for that ipoc is a duplicate
    (``duplicate``), one off the stream is ``out_of_stream``: neither replaces anything.
    One for a cycle not published yet (:meth:`open`) cannot be an answer: refused at once
    (``ahead``), except the next cycle's: the fusion-servo computes cycle n's correction
    from the frames of cycle n-1 and sends it as soon as they are in, usually before state n
    (``AHEAD_CYCLES``; it waits here for its cycle). At most ``capacity`` entries are held;
    a full inbox drops a refused entry, the farthest-future first (the newcomer when it is
    that one), and a winner only when there is none, the oldest (``overflow``): the current
    cycle's winner is never pushed out.
    """

    def __init__(self, capacity: int = 64, stream: CorrectionStream | None = None) -> None:
        self.stream = stream or CorrectionStream()
        self._winners: dict[int, InboxEntry] = {}
        self._others: list[InboxEntry] = []
        self._cv = threading.Condition()
        self._capacity = capacity
        self._open_ipoc = 0
        self.duplicate = self.out_of_stream = self.ahead = self.overflow = self.stale = 0

    def open(self, ipoc: int) -> None:
        """Cycle ``ipoc``'s state is about to be published: corrections up to it may come."""
        with self._cv:
            self._open_ipoc = max(self._open_ipoc, ipoc)

    def put(self, ipoc: int, seq: int, rkorr_mm_deg: tuple[float, ...],
            received_at_s: float) -> None:
        """A correction as it came (``seq``: its publisher's), judged and kept or counted."""
        with self._cv:
            if ipoc > self._open_ipoc + AHEAD_CYCLES:
                self.ahead += 1
                return
            winner = self.stream.accept(ipoc, seq) and ipoc not in self._winners
            if not winner:
                self.duplicate += ipoc in self._winners
                self.out_of_stream += ipoc not in self._winners
            if self._make_room(ipoc, winner):
                entry = InboxEntry(ipoc, tuple(rkorr_mm_deg), received_at_s, winner)
                if winner:
                    self._winners[ipoc] = entry
                else:
                    self._others.append(entry)
            self._cv.notify_all()

    def _make_room(self, ipoc: int, winner: bool) -> bool:
        """Free a place if full (see the class docstring); False: drop the newcomer."""
        if len(self._winners) + len(self._others) < self._capacity:
            return True
        self.overflow += 1
        if self._others:
            far = max(range(len(self._others)), key=lambda i: self._others[i].ipoc)
            if not winner and ipoc >= self._others[far].ipoc:
                return False
            del self._others[far]
            return True
        if not winner:
            return False
        del self._winners[min(self._winners)]
        return True

    def take(self, ipoc: int, deadline_s: float) -> tuple[float, ...] | None:
        """The winner for ``ipoc`` if it was received by ``deadline_s``, else None; winners
        for earlier ipocs are discarded (``stale``: they came too late to be used), and so
        is every refused entry up to ``ipoc`` (counted when it came)."""
        with self._cv:
            old = [k for k in self._winners if k < ipoc]
            for k in old:
                del self._winners[k]
            self.stale += len(old)
            self._others = [e for e in self._others if e.ipoc > ipoc]
            item = self._winners.pop(ipoc, None)
        if item is None or item.received_at_s > deadline_s:
            self.stale += item is not None
            return None
        return item.rkorr_mm_deg

    def drain(self, up_to_ipoc: int) -> list[InboxEntry]:
        """Take everything for cycles up to ``up_to_ipoc`` (the one closing), in ipoc order,
        each ipoc's winner before its refused entries; the next cycle's stay for it."""
        with self._cv:
            entries = [e for e in (*self._winners.values(), *self._others)
                       if e.ipoc <= up_to_ipoc]
            self._winners = {k: e for k, e in self._winners.items() if k > up_to_ipoc}
            self._others = [e for e in self._others if e.ipoc > up_to_ipoc]
        return sorted(entries, key=lambda e: (e.ipoc, not e.winner))

    def wait_for(self, ipoc: int, timeout_s: float, stop: threading.Event) -> bool:
        """Wait until a winner for ``ipoc`` is in (True), or timeout / ``stop`` (False)."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while ipoc not in self._winners:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or stop.is_set():
                    return False
                self._cv.wait(min(remaining, 0.05))
            return True

    @property
    def refused(self) -> int:
        """Corrections refused so far: ahead, duplicate or off the servo's stream."""
        return self.ahead + self.duplicate + self.out_of_stream


class Ring:
    """The last ``n`` samples of a timing (thread-safe), summarised as percentiles."""

    def __init__(self, n: int = 8192) -> None:
        self._buf = np.full(n, np.nan)
        self._i = 0
        self._lock = threading.Lock()

    def add(self, value: float) -> None:
        with self._lock:
            self._buf[self._i % len(self._buf)] = value
            self._i += 1

    def summary(self) -> dict[str, float]:
        """``{"n", "p50", "p99", "max"}`` of the samples held (NaN when empty)."""
        with self._lock:
            held = self._buf[~np.isnan(self._buf)].copy()
        if held.size == 0:
            return {"n": 0, "p50": float("nan"), "p99": float("nan"), "max": float("nan")}
        p50, p99 = np.percentile(held, [50, 99])
        return {"n": int(held.size), "p50": float(p50), "p99": float(p99),
                "max": float(held.max())}


class BusSide:
    """What both backends are on the bus: a ``robot/state`` publisher (realtime), the
    ``robot/correction`` subscription into :attr:`inbox`, the ``robot/command`` queryable.

    A subclass implements ``_on_command`` and calls :meth:`_listen` at the end of its
    ``__init__`` (no callback may run before its fields exist).
    """

    def __init__(self, bus: Bus, mode: str, clock: Callable[[], float] = time.monotonic) -> None:
        self.bus, self.mode, self.clock = bus, mode, clock
        self.inbox = CorrectionInbox()
        self._correction_key = bus.key(RobotCorrection.KEY)
        self._pub = bus.publisher(RobotState, realtime=True)
        self.answer_us = Ring()
        """State sent -> its correction received here, us (0: it was here before the state)."""
        self._sent: tuple[int, float] | None = None  # (ipoc, clock s) of the newest state

    def _listen(self) -> None:
        self.bus.subscribe(RobotCorrection.KEY, RobotCorrection, self._on_correction)
        self.bus.queryable(COMMAND_KEY, self._on_command)

    def _on_correction(self, msg: RobotCorrection, _key: str) -> None:
        received_at_s = self.clock()
        self.note_answer(msg.ipoc, received_at_s)
        self.inbox.put(msg.ipoc, msg.seq, msg.rkorr, received_at_s)

    def note_answer(self, ipoc: int, received_at_s: float) -> None:
        """Time a correction for the newest state (or one ahead of it, as 0) into
        :attr:`answer_us`; older ones are not answers to time."""
        sent = self._sent
        if sent is None or ipoc < sent[0]:
            return
        self.answer_us.add(max(0.0, received_at_s - sent[1]) * 1e6 if ipoc == sent[0] else 0.0)

    def _on_command(self, cmd: Command) -> Reply:
        raise NotImplementedError

    @property
    def bus_rejected(self) -> int:
        """Correction payloads the bus dropped as undecodable or invalid, so far."""
        return self.bus.rejects.get(self._correction_key, 0)

    def state_message(self, **fields: object) -> RobotState:
        """A ``robot/state`` in this adapter's mode (not sent)."""
        return RobotState(mode=self.mode, **fields)

    def send(self, msg: RobotState) -> None:
        """Publish a state (the publisher stamps ``seq`` and ``t_ns`` now); its cycle's
        corrections may come from now on."""
        self.inbox.open(msg.ipoc)
        self._sent = (msg.ipoc, self.clock())
        self._pub.put(msg)

    def status_common(self, ipoc: int, status: str, stop_reason: str, active: bool,
                      counters: object) -> dict:
        """The ``status`` reply fields both backends give (each adds its own).

        ``superseded``: later corrections for an ipoc that had one (the name is from when
        they replaced it; now the first stays); ``out_of_stream``, ``ahead``: refused as
        not the servo's (:class:`CorrectionInbox`); ``stream_resyncs``: a restarted servo.
        """
        inbox = self.inbox
        return {"mode": self.mode, "ipoc": ipoc, "status": status, "stop_reason": stop_reason,
                "active": active, "counters": dataclasses.asdict(counters),
                "bus_rejected": self.bus_rejected, "superseded": inbox.duplicate,
                "out_of_stream": inbox.out_of_stream, "ahead": inbox.ahead,
                "stream_resyncs": inbox.stream.resyncs, "answer_us": self.answer_us.summary()}


# -- the process: signals, bus, start-up, priority, sleeping ----------------------------------

def install_named_stop_handlers() -> tuple[threading.Event, list[str]]:
    """The shared SIGINT/SIGTERM handlers, plus the name of the signal that came."""
    stop = install_signal_handlers()
    names: list[str] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        inner = signal.getsignal(sig)

        def handler(signum: int, frame: object, inner: Callable = inner) -> None:
            names.append(signal.Signals(signum).name)
            inner(signum, frame)

        signal.signal(sig, handler)
    return stop, names


def shutdown_reason(signal_names: list[str], unnamed: str = "stop requested") -> str:
    """``"shutdown: SIGTERM"`` (the last signal that came), or ``"shutdown: <unnamed>"``."""
    return f"shutdown: {signal_names[-1] if signal_names else unnamed}"


def open_bus(args: argparse.Namespace) -> Bus:
    """The adapter's Zenoh session (either backend), from the bus flags."""
    return Bus(args.cell, SERVICE, bus_config_from_args(args))


def check_wait_args(args: argparse.Namespace) -> tuple[str, ...]:
    """The ``--wait-for`` services (sorted, each once), checked with ``--wait-for-s``
    before anything is opened; ConfigError says which flag is wrong."""
    if not args.wait_for_s >= 0:
        raise ConfigError(f"--wait-for-s {args.wait_for_s}: must be 0 or more (s)")
    return tuple(sorted({check_name("--wait-for service", name) for name in args.wait_for}))


def wait_for_services(bus: Bus, args: argparse.Namespace, stop: threading.Event,
                      logger: logging.Logger = log) -> bool:
    """Before the first message: wait up to ``--wait-for-s`` for the liveliness tokens of
    the ``--wait-for`` services (none: at once), returning early on ``stop``; True when all
    are seen, else one warning line and False (the service starts anyway)."""
    services, timeout_s = check_wait_args(args), args.wait_for_s
    deadline_s = time.monotonic() + timeout_s
    while services and not stop.is_set():
        if bus.wait_for_alive(services, min(0.1, max(deadline_s - time.monotonic(), 0.0))):
            return True
        if time.monotonic() >= deadline_s:
            logger.warning("--wait-for: %s not seen within %g s on cell %s; starting anyway "
                           "(their first messages may be missed)",
                           ", ".join(sorted(set(services) - bus.alive())), timeout_s, bus.cell)
            return False
    return not services


def set_realtime_priority(priority: int) -> None:
    """SCHED_FIFO ``priority`` for every thread of this process, Zenoh's too (call it after
    the bus is open; threads started later inherit it from the thread that starts them).

    The deadline path of a cycle crosses Zenoh's receive and transmit threads as much as the
    loop thread: with the loop thread alone under SCHED_FIFO the cell was no less late
    (docs/BENCHMARKS.md, cell-load ``rt50``); with every thread it was. The threads sleep
    most of each cycle, and the kernel's RT throttling still bounds them. Without the
    permission the service runs on with a warning.
    """
    if priority == 0:
        return
    try:
        for tid in _thread_ids():
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as exc:
        log.warning("cannot use SCHED_FIFO priority %d (%s): normal scheduling", priority, exc)


def _thread_ids() -> list[int]:
    """This process's thread ids (Linux ``/proc/self/task``; the caller alone elsewhere)."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def sleep_until(clock: Callable[[], float], target_s: float, spin_s: float) -> None:
    """Sleep until ``spin_s`` before ``target_s``, then spin (yielding the GIL) until it."""
    remaining_s = target_s - clock()
    if remaining_s > spin_s:
        time.sleep(remaining_s - spin_s)
    while clock() < target_s:
        time.sleep(0)

"""``ibvs robot-adapter``: the KRC-1 external-control emulation on the bus, the cell's clock.

A thin shell around :class:`common.krc.KrcController` (the controller's rules): every IPO cycle
it publishes ``robot/state`` (PROTOCOL.md), collects the ``robot/correction`` replies that came
in, and closes the cycle at its deadline. Two modes of time (ARCHITECTURE.md):

* ``realtime``: cycle n starts at ``t0 + n * cycle_s`` on ``time.monotonic`` (drift-free: sleep
  until just before the start, then spin briefly); replies are judged at ``start + deadline``.
* ``lockstep``: simulated time ``(ipoc - 1) * cycle_s``; the next cycle starts as soon as the
  reply for the current ipoc arrived, or, when ``--lockstep-timeout`` of wall-clock time passed
  without one, the cycle counts as late. Same seed and same replies give the same states.

Backends (``--backend``): ``emulated`` (above: the controller in this process) or ``rsi-udp``
(:mod:`services.rsi_adapter`: the sensor side of KUKA Ethernet RSI XML, for a real controller
or ``ibvs krc-emulator``). Same ``robot/state`` contract: the servo cannot tell them apart.
This module holds the command (flags, dispatch on ``--backend``), what both backends share
(:class:`CorrectionInbox`, :class:`Ring`, :class:`BusSide`, the shutdown signal names) and the
emulated backend.

Commands (a Zenoh get on ``ibvs/<cell>/robot/command`` with a ``Command`` payload):
``enable`` (re-enable after a stop), ``start`` (sensor-guided motion on), ``stop`` (args
``reason``), ``status`` (state, counters, timing). SIGINT/SIGTERM publish a last ``stopped``
state with ``stop_reason = "shutdown: SIGTERM"`` (or SIGINT), close the session, exit 0.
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
from pathlib import Path

import numpy as np

from common.bus import Bus
from common.errors import ConfigError, UserError
from common.krc import KrcConfig, KrcController, RobotStateData, next_cycle
from common.messages import Command, Reply, RobotCorrection, RobotState
from services._common import (
    add_bus_arguments,
    bus_config_from_args,
    install_signal_handlers,
    setup_logging,
)

log = logging.getLogger("robot-adapter")
SERVICE = "robot-adapter"
COMMAND_KEY = "robot/command"
MODES = ("realtime", "lockstep")
BACKENDS = ("emulated", "rsi-udp")


# -- flags and config (both backends; the controller flags also serve ibvs krc-emulator) --------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The adapter's flags plus the shared bus flags."""
    add_bus_arguments(parser)
    add_controller_arguments(parser.add_argument_group("robot-adapter"))
    add_rsi_arguments(parser.add_argument_group("rsi-udp backend (a real KUKA controller, or "
                                                "`ibvs krc-emulator`)"))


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
    group.add_argument("--spin-ms", type=float, default=1.0, metavar="MS",
                       help="realtime: busy-wait this long before each cycle start, for a "
                            "low jitter (default 1)")
    group.add_argument("--rt-priority", type=int, default=0, metavar="P",
                       help="realtime: run the cycle thread under SCHED_FIFO priority P "
                            "(1-99; needs CAP_SYS_NICE; default 0 = normal scheduling)")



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
    if not 0 <= args.rt_priority <= 99:
        raise ConfigError(f"--rt-priority {args.rt_priority}: must be 0 (off) or 1..99")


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



# -- shared by both backends: the reply handoff, timing stats, the bus side ---------------------

class CorrectionInbox:
    """Thread-safe handoff of replies from the Zenoh thread to the cycle loop.

    Keeps the latest reply per ipoc (a newer one for the same ipoc replaces the older, counted
    in ``superseded``) and at most ``capacity`` ipocs (the oldest dropped, ``overflow``).
    """

    def __init__(self, capacity: int = 64) -> None:
        self._items: dict[int, tuple[tuple[float, ...], float]] = {}
        self._cv = threading.Condition()
        self._capacity = capacity
        self.superseded = 0
        self.overflow = 0
        self.stale = 0

    def put(self, ipoc: int, rkorr_mm_deg: tuple[float, ...], received_at_s: float) -> None:
        with self._cv:
            if ipoc in self._items:
                self.superseded += 1
            elif len(self._items) >= self._capacity:
                del self._items[min(self._items)]
                self.overflow += 1
            self._items[ipoc] = (rkorr_mm_deg, received_at_s)
            self._cv.notify_all()

    def take(self, ipoc: int, deadline_s: float) -> tuple[float, ...] | None:
        """The reply for ``ipoc`` if it was received by ``deadline_s``, else None; replies for
        earlier ipocs are discarded (``stale``: they came too late to be used)."""
        with self._cv:
            old = [k for k in self._items if k < ipoc]
            for k in old:
                del self._items[k]
            self.stale += len(old)
            item = self._items.pop(ipoc, None)
        if item is None or item[1] > deadline_s:
            self.stale += item is not None
            return None
        return item[0]

    def drain(self) -> list[tuple[int, tuple[float, ...], float]]:
        """Take everything: ``[(ipoc, rkorr_mm_deg, received_at_s)]`` in ipoc order."""
        with self._cv:
            items, self._items = self._items, {}
        return [(ipoc, *items[ipoc]) for ipoc in sorted(items)]

    def wait_for(self, ipoc: int, timeout_s: float, stop: threading.Event) -> bool:
        """Wait until a reply for ``ipoc`` is in (True), or timeout / ``stop`` (False)."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while ipoc not in self._items:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or stop.is_set():
                    return False
                self._cv.wait(min(remaining, 0.05))
            return True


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

    def _listen(self) -> None:
        self.bus.subscribe(RobotCorrection.KEY, RobotCorrection, self._on_correction)
        self.bus.queryable(COMMAND_KEY, self._on_command)

    def _on_correction(self, msg: RobotCorrection, _key: str) -> None:
        self.inbox.put(msg.ipoc, msg.rkorr, self.clock())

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
        """Publish a state (the publisher stamps ``seq`` and ``t_ns`` now)."""
        self._pub.put(msg)

    def status_common(self, ipoc: int, status: str, stop_reason: str, active: bool,
                      counters: object) -> dict:
        """The ``status`` reply fields both backends give (each adds its own)."""
        return {"mode": self.mode, "ipoc": ipoc, "status": status, "stop_reason": stop_reason,
                "active": active, "counters": dataclasses.asdict(counters),
                "bus_rejected": self.bus_rejected, "superseded": self.inbox.superseded}


# -- the emulated backend: the controller in this process ---------------------------------------

class Adapter(BusSide):
    """The controller on the bus: publishes states, takes replies and commands.

    Every call into the (not thread-safe) controller holds ``_lock``: the cycle loop on the
    main thread, and command handlers on Zenoh threads.
    """

    def __init__(self, bus: Bus, core: KrcController, mode: str,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(bus, mode, clock)
        self.core = core
        self.start_lag_us = Ring()  # actual minus scheduled cycle start (realtime)
        self.publish_lag_us = Ring()  # scheduled cycle start to its state sent (realtime)
        self.latency_us = Ring()  # correction t_ns -> receipt here (one-way, same host)
        self.skipped_cycles = 0
        self._lock = threading.Lock()
        self._listen()

    # -- Zenoh threads: tiny ------------------------------------------------------------------

    def _on_correction(self, msg: RobotCorrection, _key: str) -> None:
        received_at_s = self.clock()
        self.latency_us.add((time.time_ns() - msg.t_ns) / 1e3)
        self.inbox.put(msg.ipoc, msg.rkorr, received_at_s)

    def _on_command(self, cmd: Command) -> Reply:
        with self._lock:
            try:
                message = self._do_command(cmd)
            except ValueError as exc:
                return Reply(ok=False, message=str(exc), data=self._status_data())
            return Reply(ok=True, message=message, data=self._status_data())

    def _do_command(self, cmd: Command) -> str:
        if cmd.command == "enable":
            self.core.enable()
            return "enabled: running, delay reset"
        if cmd.command == "start":
            self.core.start_motion()
            return "sensor-guided motion active"
        if cmd.command == "stop":
            self.core.stop(str(cmd.args.get("reason", "stopped by command")))
            return "stopped"
        if cmd.command == "status":
            return self.core.state().status
        raise ValueError(f"unknown command {cmd.command!r}; use enable, start, stop or status")

    def _status_data(self) -> dict:
        state = self.core.state()
        return {**self.status_common(state.ipoc, state.status, state.stop_reason, state.active,
                                     state.counters),
                "rsol": list(state.rsol_mm_deg), "rist": list(state.rist_mm_deg),
                "overflow": self.inbox.overflow, "skipped_cycles": self.skipped_cycles,
                "start_lag_us": self.start_lag_us.summary(),
                "publish_lag_us": self.publish_lag_us.summary(),
                "latency_us": self.latency_us.summary(),
                "config": dataclasses.asdict(self.core.config)}

    # -- the cycle -----------------------------------------------------------------------------

    def prepare(self, start_s: float) -> tuple[RobotStateData, RobotState]:
        """Open the cycle starting at ``start_s`` and build its state message (not sent)."""
        with self._lock:
            state = self.core.start_cycle(start_s)
        c = state.counters
        rejected = (c.rejected_ipoc + c.rejected_late + c.rejected_value + self.inbox.overflow
                    + self.bus_rejected)
        return state, self.state_message(
            ipoc=state.ipoc, rist=state.rist_mm_deg, rsol=state.rsol_mm_deg,
            delay=state.delay, status=state.status, stop_reason=state.stop_reason,
            active=state.active, late=c.consecutive_late, clamped=c.clamped, rejected=rejected,
            dropped=self.bus_rejected + c.rejected_ipoc)  # bad payloads, wrong ipoc

    def begin(self, start_s: float) -> RobotStateData:
        """Open a cycle and publish its state at once."""
        state, msg = self.prepare(start_s)
        self.send(msg)
        return state

    def finish(self, now_s: float, received_at_s: float | None = None) -> None:
        """Judge every reply in the inbox (at its receipt time, or ``received_at_s``), close."""
        with self._lock:
            for ipoc, rkorr, t_s in self.inbox.drain():
                self.core.submit_correction(ipoc, rkorr, t_s if received_at_s is None
                                            else received_at_s)
            self.core.end_cycle(now_s)

    def shutdown(self, reason: str) -> None:
        """Stop with ``reason`` (naming an earlier stop's reason too) and publish it as the
        state of one last cycle."""
        with self._lock:
            earlier = self.core.state().stop_reason
            self.core.stop(f"{reason} (after {earlier})" if earlier else reason, replace=True)
            start_s = self.core.ipoc * self.core.config.cycle_s
        if self.mode == "realtime":
            start_s = self.clock()
        self.begin(start_s)



# -- the loops ----------------------------------------------------------------------------------

def sleep_until(clock: Callable[[], float], target_s: float, spin_s: float) -> None:
    """Sleep until ``spin_s`` before ``target_s``, then spin (yielding the GIL) until it."""
    remaining_s = target_s - clock()
    if remaining_s > spin_s:
        time.sleep(remaining_s - spin_s)
    while clock() < target_s:
        time.sleep(0)


def run_realtime(adapter: Adapter, stop: threading.Event, spin_s: float) -> None:
    """Cycle n starts at ``t0 + n * cycle_s``; its replies are judged at the deadline.

    The state is built ``spin_s`` before the start (a command arriving in that window shows
    in the next cycle's state); at the start only the stamping and sending remain.

    A cycle that would start more than half a deadline late is skipped (counted in
    ``skipped_cycles``): the servo would not have the time to answer it.
    """
    cfg = adapter.core.config
    t0_s = adapter.clock() + cfg.cycle_s
    n = 0
    while not stop.is_set():
        start_s = t0_s + n * cfg.cycle_s
        sleep_until(adapter.clock, start_s - spin_s, 0.0)
        _, msg = adapter.prepare(start_s)  # the work before the start: only the send at it
        sleep_until(adapter.clock, start_s, spin_s)
        adapter.start_lag_us.add((adapter.clock() - start_s) * 1e6)
        adapter.send(msg)
        adapter.publish_lag_us.add((adapter.clock() - start_s) * 1e6)
        deadline_s = start_s + cfg.deadline_s
        sleep_until(adapter.clock, deadline_s, 0.0)
        adapter.finish(max(adapter.clock(), deadline_s))
        n, skipped = next_cycle(t0_s, cfg.cycle_s, n, adapter.clock(), cfg.deadline_s / 2)
        adapter.skipped_cycles += skipped


def run_lockstep(adapter: Adapter, stop: threading.Event, timeout_s: float) -> None:
    """Simulated time: cycle k starts at ``(k - 1) * cycle_s`` and ends when its reply came
    (received at the start, on time) or after ``timeout_s`` of wall clock (late)."""
    cycle_s = adapter.core.config.cycle_s
    while not stop.is_set():
        start_s = adapter.core.ipoc * cycle_s
        state = adapter.begin(start_s)
        arrived = adapter.inbox.wait_for(state.ipoc, timeout_s, stop)
        adapter.finish(start_s + cycle_s,
                       received_at_s=start_s if arrived else start_s + cycle_s)


# -- the process: priority, signals, dispatch ---------------------------------------------------

def set_realtime_priority(priority: int) -> None:
    """SCHED_FIFO for the calling thread only (Zenoh's threads keep normal scheduling).

    The loop sleeps most of each cycle, so it takes little CPU; the kernel's RT throttling
    still bounds it. Without the permission the adapter runs on with a warning.
    """
    if priority == 0:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as exc:
        log.warning("cannot use SCHED_FIFO priority %d (%s): normal scheduling", priority, exc)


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


def run(args: argparse.Namespace) -> int:
    """Run the adapter until SIGINT/SIGTERM; 0 after a clean shutdown."""
    setup_logging(args.log_level)
    cfg = krc_config_from_args(args)
    check_controller_args(args, cfg)
    if args.backend == "rsi-udp":
        from services.rsi_adapter import run_rsi_backend  # the emulated run never needs it

        return run_rsi_backend(args, cfg)
    return run_emulated(args, cfg)


def run_emulated(args: argparse.Namespace, cfg: KrcConfig) -> int:
    """``--backend emulated``: the controller in this process, in ``--mode``'s time."""
    stop, signal_names = install_named_stop_handlers()
    with open_bus(args) as bus:
        adapter = Adapter(bus, KrcController(cfg), args.mode)
        log.info("robot-adapter on cell %s, %s mode, cycle %.0f ms, max late %d",
                 args.cell, args.mode, cfg.cycle_s * 1e3, cfg.max_late)
        if args.mode == "realtime":
            set_realtime_priority(args.rt_priority)
            run_realtime(adapter, stop, args.spin_ms / 1e3)
        else:
            run_lockstep(adapter, stop, args.lockstep_timeout)
        adapter.shutdown(shutdown_reason(signal_names))
        log.info("robot-adapter stopped: %s", adapter.core.state().counters)
    return 0

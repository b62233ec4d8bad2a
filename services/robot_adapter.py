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
(:class:`RsiAdapter`): the sensor side of KUKA Ethernet RSI XML for a real controller or
``ibvs krc-emulator``: each ``<Rob>`` on ``--rsi-listen`` becomes ``robot/state`` (ipoc from
IPOC, rist/rsol/delay from RIst/RSol/Delay, stopped with the reason of ``<Stop Reason>``), and
is answered to its sender with that ipoc's ``robot/correction``, or zero (counted late) after
``--rsi-reply-ms`` (lockstep: ``--lockstep-timeout``). Bad packets are dropped unanswered and
counted (common.krc.rsi); only ``status`` is served on ``robot/command`` (the controller
decides enable/stop). Same ``robot/state`` contract: the servo cannot tell them apart.

Commands (a Zenoh get on ``ibvs/<cell>/robot/command`` with a ``Command`` payload):
``enable`` (re-enable after a stop), ``start`` (sensor-guided motion on), ``stop`` (args
``reason``), ``status`` (state, counters, timing). SIGINT/SIGTERM publish a last ``stopped``
state with ``stop_reason = "shutdown: SIGTERM"`` (or SIGINT), close the session, exit 0.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import math
import os
import signal
import socket
import threading
import time
import tomllib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common.bus import Bus, RateLimitedLog
from common.errors import ConfigError, UserError
from common.krc import (
    DEFAULT_START_POSE_MM_DEG,
    KrcConfig,
    KrcController,
    RobotStateData,
    next_cycle,
)
from common.krc.rsi import (
    MAX_PACKET_BYTES,
    RobPacket,
    RobReceiver,
    RsiPacketError,
    RsiSensor,
)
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The adapter's flags plus the shared bus flags."""
    add_bus_arguments(parser)
    add_controller_arguments(parser.add_argument_group("robot-adapter"))
    group = parser.add_argument_group("rsi-udp backend (a real KUKA controller, or "
                                      "`ibvs krc-emulator`)")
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


class Adapter:
    """The controller on the bus: publishes states, takes replies and commands.

    Every call into the (not thread-safe) controller holds ``_lock``: the cycle loop on the
    main thread, and command handlers on Zenoh threads.
    """

    def __init__(self, bus: Bus, core: KrcController, mode: str,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.bus, self.core, self.mode, self.clock = bus, core, mode, clock
        self.inbox = CorrectionInbox()
        self.start_lag_us = Ring()  # actual minus scheduled cycle start (realtime)
        self.publish_lag_us = Ring()  # scheduled cycle start to its state sent (realtime)
        self.latency_us = Ring()  # correction t_ns -> receipt here (one-way, same host)
        self.skipped_cycles = 0
        self._lock = threading.Lock()
        self._correction_key = bus.key(RobotCorrection.KEY)
        self._pub = bus.publisher(RobotState, realtime=True)
        bus.subscribe(RobotCorrection.KEY, RobotCorrection, self._on_correction)
        bus.queryable(COMMAND_KEY, self._on_command)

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
        return {"mode": self.mode, "ipoc": state.ipoc, "status": state.status,
                "stop_reason": state.stop_reason, "active": state.active,
                "rsol": list(state.rsol_mm_deg), "rist": list(state.rist_mm_deg),
                "counters": dataclasses.asdict(state.counters),
                "bus_rejected": self.bus.rejects.get(self._correction_key, 0),
                "superseded": self.inbox.superseded, "overflow": self.inbox.overflow,
                "skipped_cycles": self.skipped_cycles,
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
                    + self.bus.rejects.get(self._correction_key, 0))
        return state, RobotState(
            ipoc=state.ipoc, rist=state.rist_mm_deg, rsol=state.rsol_mm_deg,
            delay=state.delay, status=state.status, stop_reason=state.stop_reason,
            mode=self.mode, active=state.active, late=c.consecutive_late, clamped=c.clamped,
            rejected=rejected)

    def send(self, msg: RobotState) -> None:
        """Publish a prepared state (the publisher stamps ``seq`` and ``t_ns`` now)."""
        self._pub.put(msg)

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


def run(args: argparse.Namespace) -> int:
    """Run the adapter until SIGINT/SIGTERM; 0 after a clean shutdown."""
    setup_logging(args.log_level)
    cfg = krc_config_from_args(args)
    check_controller_args(args, cfg)
    if args.backend == "rsi-udp":
        return run_rsi_backend(args)
    stop, signal_names = install_named_stop_handlers()
    with Bus(args.cell, SERVICE, bus_config_from_args(args)) as bus:
        adapter = Adapter(bus, KrcController(cfg), args.mode)
        log.info("robot-adapter on cell %s, %s mode, cycle %.0f ms, max late %d",
                 args.cell, args.mode, cfg.cycle_s * 1e3, cfg.max_late)
        if args.mode == "realtime":
            set_realtime_priority(args.rt_priority)
            run_realtime(adapter, stop, args.spin_ms / 1e3)
        else:
            run_lockstep(adapter, stop, args.lockstep_timeout)
        adapter.shutdown(f"shutdown: {signal_names[-1] if signal_names else 'stop requested'}")
        log.info("robot-adapter stopped: %s", adapter.core.state().counters)
    return 0


# -- the rsi-udp backend: the sensor side of KUKA Ethernet RSI ----------------------------------

class RsiAdapter:
    """The sensor side of RSI on the bus: every accepted ``<Rob>`` becomes ``robot/state``
    (same contract as the emulated backend), and is answered to its sender with the servo's
    ``robot/correction`` for that ipoc, or zero by the reply deadline (common.krc.rsi).

    ``reply_s``: how long after a packet arrived the answer goes out at the latest.
    Counters are guarded by ``_lock`` (the loop thread writes, command handlers read).
    """

    def __init__(self, bus: Bus, sock: socket.socket, receiver: RobReceiver,
                 sensor: RsiSensor, mode: str, reply_s: float, stop: threading.Event,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.bus, self.sock, self.receiver, self.sensor = bus, sock, receiver, sensor
        self.mode, self.reply_s, self.clock = mode, reply_s, clock
        self.inbox = CorrectionInbox()
        self.answer_us = Ring()  # packet received -> answer sent, in this process
        self.send_errors = 0
        self.last_ipoc, self.last_stop_reason, self.link_up = 0, "", False
        self.last_packet: RobPacket | None = None
        self.last_packet_s = -math.inf
        self.stop = stop
        self._lock = threading.Lock()
        self._warn = RateLimitedLog(log)
        self._correction_key = bus.key(RobotCorrection.KEY)
        self._pub = bus.publisher(RobotState, realtime=True)
        bus.subscribe(RobotCorrection.KEY, RobotCorrection, self._on_correction)
        bus.queryable(COMMAND_KEY, self._on_command)

    def _on_correction(self, msg: RobotCorrection, _key: str) -> None:
        self.inbox.put(msg.ipoc, msg.rkorr, self.clock())

    def _on_command(self, cmd: Command) -> Reply:
        if cmd.command == "status":
            return Reply(ok=True, message="stopped" if self.last_stop_reason else "running",
                         data=self.status_data())
        if cmd.command in ("enable", "start", "stop"):
            return Reply(ok=False, data=self.status_data(), message=(
                f"{cmd.command}: the rsi-udp backend is the sensor side; the controller "
                "decides (real KUKA: restart the RSI program, deploy/rsi/; ibvs krc-emulator: "
                "kill -USR1 its pid to re-enable)"))
        return Reply(ok=False, message=f"unknown command {cmd.command!r}; use status "
                                       f"(enable, start, stop belong to the controller)")

    def status_data(self) -> dict:
        with self._lock:
            return {"backend": "rsi-udp", "mode": self.mode, "ipoc": self.last_ipoc,
                    "status": "stopped" if self.last_stop_reason else "running",
                    "stop_reason": self.last_stop_reason, "active": self.sensor.active,
                    "link_up": self.link_up, "listen": sock_address(self.sock),
                    "accepted": self.receiver.accepted, "dropped": dict(self.receiver.dropped),
                    "counters": dataclasses.asdict(self.sensor.counters),
                    "stale_corrections": self.inbox.stale, "superseded": self.inbox.superseded,
                    "bus_rejected": self.bus.rejects.get(self._correction_key, 0),
                    "send_errors": self.send_errors, "reply_ms": self.reply_s * 1e3,
                    "answer_us": self.answer_us.summary()}

    def handle(self, data: bytes, addr: tuple[str, int], t_in_s: float) -> None:
        """One datagram: drop it (counted), or publish its state and answer it."""
        with self._lock:
            try:
                pkt = self.receiver.accept(data, addr, t_in_s)
            except RsiPacketError as exc:
                self._warn.warning(exc.kind, f"dropped an RSI packet from {addr[0]}:{addr[1]}: "
                                             f"{exc}")
                return
            ipoc = self.sensor.cycle_of(pkt)
            self.last_ipoc, self.last_stop_reason, self.link_up = ipoc, pkt.stop_reason, True
            self.last_packet, self.last_packet_s = pkt, t_in_s
        self._publish(ipoc, pkt)
        deadline_s = t_in_s + self.reply_s
        self.inbox.wait_for(ipoc, deadline_s - self.clock(), self.stop)
        rkorr = self.inbox.take(ipoc, deadline_s)
        with self._lock:
            answer = self.sensor.answer(pkt, rkorr)
        try:
            self.sock.sendto(answer, addr)
        except OSError as exc:
            self.send_errors += 1
            self._warn.warning("send", f"cannot answer {addr[0]}:{addr[1]}: {exc}")
        self.answer_us.add((self.clock() - t_in_s) * 1e6)

    def _publish(self, ipoc: int, pkt: RobPacket) -> None:
        c = self.sensor.counters
        self._pub.put(RobotState(
            ipoc=ipoc, rist=pkt.rist_mm_deg, rsol=pkt.rsol_mm_deg, delay=pkt.delay,
            status="stopped" if pkt.stop_reason else "running", stop_reason=pkt.stop_reason,
            mode=self.mode, active=self.sensor.active and not pkt.stop_reason,
            late=c.consecutive_late,
            rejected=self.inbox.stale + self.bus.rejects.get(self._correction_key, 0)))

    def publish_stopped(self, reason: str) -> None:
        """A ``stopped`` state for the cycle after the last (link lost, shutdown); the poses
        of the last accepted packet, or the default start pose before any."""
        with self._lock:
            self.link_up, self.last_stop_reason = False, reason
            self.last_ipoc += 1
            ipoc = self.last_ipoc
        last = self.last_packet or RobPacket(0, DEFAULT_START_POSE_MM_DEG,
                                             DEFAULT_START_POSE_MM_DEG, 0)
        self._publish(ipoc, dataclasses.replace(last, stop_reason=reason))



def serve_rsi(adapter: RsiAdapter, link_timeout_s: float) -> None:
    """Receive and answer ``<Rob>`` packets until ``adapter.stop``; when none was accepted
    for ``link_timeout_s`` after the link was up, publish one ``stopped`` state."""
    adapter.sock.settimeout(min(0.05, link_timeout_s / 4))
    while not adapter.stop.is_set():
        try:
            data, addr = adapter.sock.recvfrom(MAX_PACKET_BYTES + 1)  # +1: oversize shows
        except TimeoutError:
            data = b""
        except OSError as exc:  # e.g. an ICMP error of an earlier answer: keep serving
            adapter.send_errors += 1
            log.debug("recvfrom: %s", exc)
            data = b""
        if data:
            adapter.handle(data, addr[:2], adapter.clock())
        if adapter.link_up and adapter.clock() - adapter.last_packet_s > link_timeout_s:
            adapter.publish_stopped(f"RSI link lost: no packet from the controller for "
                                    f"{link_timeout_s:g} s")


def open_udp(host_port: tuple[str, int | None], flag: str) -> socket.socket:
    """A UDP socket bound to ``(host, port)``; UserError if the address cannot be bound."""
    host, port = host_port
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port or 0))
    except OSError as exc:
        sock.close()
        raise UserError(f"{flag} {host}:{port}: cannot bind ({exc}); is the port in use, is "
                        f"the address one of this host's?") from None
    return sock


def sock_address(sock: socket.socket) -> str:
    """``HOST:PORT`` a socket is bound to."""
    host, port = sock.getsockname()[:2]
    return f"{host}:{port}"


def resolve_host(host: str, flag: str) -> str:
    """The IP address of ``host`` as ``recvfrom`` reports senders; UserError if unknown."""
    try:
        return socket.getaddrinfo(host, None, type=socket.SOCK_DGRAM)[0][4][0]
    except OSError as exc:
        raise UserError(f"{flag} {host}: cannot resolve ({exc})") from None


def rsi_timing(args: argparse.Namespace, cfg: KrcConfig) -> tuple[float, float]:
    """``(reply_s, link_timeout_s)``: realtime answers ``--rsi-reply-ms`` after a packet,
    lockstep waits ``--lockstep-timeout``; the link timeout is at least twice that wait."""
    if args.mode == "realtime" and not 0 < args.rsi_reply_ms < cfg.cycle_s * 1e3:
        raise ConfigError(f"--rsi-reply-ms {args.rsi_reply_ms}: must be positive and less "
                          f"than the {cfg.cycle_s * 1e3:g} ms cycle")
    if not args.rsi_link_timeout > 0:
        raise ConfigError(f"--rsi-link-timeout {args.rsi_link_timeout}: must be positive (s)")
    reply_s = args.lockstep_timeout if args.mode == "lockstep" else args.rsi_reply_ms / 1e3
    return reply_s, max(args.rsi_link_timeout, 2 * reply_s)


def run_rsi_backend(args: argparse.Namespace) -> int:
    """``--backend rsi-udp``: serve the RSI link until SIGINT/SIGTERM; 0 after a clean stop."""
    if not args.rsi_listen:
        raise ConfigError("--backend rsi-udp needs --rsi-listen HOST:PORT (where the "
                          "controller sends its <Rob> packets)")
    reply_s, link_timeout_s = rsi_timing(args, krc_config_from_args(args))
    peer_host, peer_port = (parse_host_port(args.rsi_peer, "--rsi-peer", port_optional=True)
                            if args.rsi_peer else (None, None))
    if peer_host is not None:
        peer_host = resolve_host(peer_host, "--rsi-peer")
    try:
        sensor = RsiSensor(args.rsi_ipoc_step)
    except ValueError as exc:
        raise ConfigError(f"--rsi-ipoc-step: {exc}") from None
    receiver = RobReceiver(peer_host, peer_port, session_gap_s=link_timeout_s)
    stop, signal_names = install_named_stop_handlers()
    with contextlib.closing(open_udp(parse_host_port(args.rsi_listen, "--rsi-listen"),
                                     "--rsi-listen")) as sock, \
            Bus(args.cell, SERVICE, bus_config_from_args(args)) as bus:
        adapter = RsiAdapter(bus, sock, receiver, sensor, args.mode, reply_s, stop)
        log.info("robot-adapter on cell %s: rsi-udp on %s, %s mode, answer within %.1f ms",
                 args.cell, sock_address(sock), args.mode, reply_s * 1e3)
        set_realtime_priority(args.rt_priority)
        serve_rsi(adapter, link_timeout_s)
        adapter.publish_stopped(f"shutdown: {signal_names[-1] if signal_names else 'stop'}")
        log.info("robot-adapter stopped: %s", adapter.status_data())
    return 0

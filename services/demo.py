"""``ibvs demo``: the paper's experiment, end to end, as separate processes over Zenoh.

1. Launch the whole cell on loopback (``ibvs launch`` with a generated host file, a free
   port, no setup): robot-adapter, sim-world, fusion-servo, four camera workers, recorder.
2. Train the Jacobian on the nominal car with the lamp and sparks on (progress is printed).
3. A new car arrives, off by the initial error (default the paper's 10 mm, 5 mm, 10 mm,
   0.01, 0.01, 0.01 rad); servo for ``--cycles`` cycles (default 300).
4. Stop the cell (every service exits cleanly, the recording is finished) and print the
   summary: cycles to converge, steady-state error per DOF, training outliers rejected, late
   cycles, where the recording and the model are.

The demo reads ground truth (``sim/truth``) only to judge the run; the servo never sees it.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

from common.bus import Bus, BusConfig
from common.closed_loop import STAY_CYCLES, TOLERANCE_MM_RAD, cycles_to_converge
from common.config import PAPER_INITIAL_ERROR_MM_RAD
from common.errors import UserError
from common.messages import RobotState, ServoStatus, SimTruth, TrainResult
from common.pose import DOFS
from services.control_client import ask, follow_training

SERVICES = ("robot-adapter", "sim-world", "fusion-servo", "camera-1", "camera-2", "camera-3",
            "camera-4", "recorder")
REPO = Path(__file__).resolve().parents[1]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``ibvs demo``."""
    parser.add_argument("--seed", type=int, default=1, help="seed of noise and disturbances")
    parser.add_argument("--initial-error", type=float, nargs=6, metavar=("X", "Y", "Z", "A",
                        "B", "C"), default=PAPER_INITIAL_ERROR_MM_RAD,
                        help="the new car's pose error: x y z in mm, a b c in rad "
                             "(default the paper's 10 5 10 0.01 0.01 0.01)")
    parser.add_argument("--record", metavar="PATH", default=None,
                        help="MCAP recording (default recordings/demo-<time>.mcap)")
    parser.add_argument("--estimator", choices=("gm", "gm-paper", "ls"), default="gm",
                        help="how training fits J: gm (robust, default), gm-paper (the "
                             "paper's IRLS from least squares), ls (least squares)")
    parser.add_argument("--lockstep", action="store_true",
                        help="simulated time: the robot waits for every correction "
                             "(deterministic; default realtime 12 ms cycles)")
    parser.add_argument("--cycles", type=int, default=300,
                        help="servo cycles after the new car arrives (default 300)")
    parser.add_argument("--config", default=str(REPO / "deploy" / "cell.toml"),
                        help="cell configuration (default deploy/cell.toml)")
    parser.add_argument("--no-disturb", action="store_true",
                        help="switch the lamp, sparks and reflections off")
    parser.add_argument("--keep-dir", action="store_true",
                        help="keep the generated host file and service logs")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def host_file_text(port: int, cell: str, config: Path, args: argparse.Namespace,
                   record: Path, model: Path) -> str:
    """The demo's host file: the whole cell on loopback."""
    mode = "lockstep" if args.lockstep else "realtime"
    sim = ["sim-world", "--seed", str(args.seed)] + (["--no-disturb"] if args.no_disturb else [])
    services = [
        ("robot-adapter", ["robot-adapter", "--mode", mode]),
        ("sim-world", sim),
        ("fusion-servo", ["fusion-servo", "--estimator", args.estimator, "--model", str(model),
                          "--recording", record.name]),
        *[(f"camera-{n}", ["camera-worker", "--camera", str(n)]) for n in range(1, 5)],
        ("recorder", ["record", "-o", str(record)]),
    ]
    lines = [f'[host]\nname = "demo"\ncell = "{cell}"\nconfig = {json.dumps(str(config))}\n',
             f'[zenoh]\nrouter = "tcp/127.0.0.1:{port}"\n']
    for name, argv in services:
        lines.append(f'[[service]]\nname = "{name}"\nargs = {json.dumps(argv)}\nrestart = true\n')
    return "\n".join(lines)


@dataclass
class Watch:
    """What the demo collects from the bus while the cell runs (callbacks only enqueue)."""

    truth: dict[int, np.ndarray] = field(default_factory=dict)
    modes: dict[int, str] = field(default_factory=dict)
    last_state: RobotState | None = None
    _cv: threading.Condition = field(default_factory=threading.Condition)
    last_status: ServoStatus | None = None

    def attach(self, bus: Bus) -> None:
        """Subscribe to the keys the summary needs."""
        bus.subscribe(SimTruth.KEY, SimTruth, self._on_truth)
        bus.subscribe(ServoStatus.KEY, ServoStatus, self._on_status)
        bus.subscribe(RobotState.KEY, RobotState, self._on_state)

    def _on_truth(self, m: SimTruth, _k: str) -> None:
        self.truth[m.ipoc] = np.array(m.pose_error)

    def _on_status(self, m: ServoStatus, _k: str) -> None:
        self.modes[m.ipoc] = m.mode
        self.last_status = m

    def robot_stopped(self) -> str:
        """The robot's stop reason with a hint, or "" while it runs."""
        state = self.last_state
        if state is None or state.status == "running":
            return ""
        hint = ""
        if "late" in state.stop_reason:
            load = os.getloadavg()[0]
            hint = (f" (load average {load:.1f} on {os.cpu_count()} cores: this machine did "
                    f"not keep the 12 ms cycle; try `ibvs demo --lockstep`)")
        return f"the robot stopped: {state.stop_reason}{hint}"

    def _on_state(self, m: RobotState, _k: str) -> None:
        with self._cv:
            self.last_state = m
            self._cv.notify_all()

    @property
    def ipoc(self) -> int:
        """The newest robot cycle seen (-1 before the first)."""
        return self.last_state.ipoc if self.last_state is not None else -1

    def wait_cycles(self, n: int, timeout_s: float) -> int:
        """Wait until ``n`` more robot cycles went by; the IPOC reached."""
        target = self.ipoc + n
        with self._cv:
            if not self._cv.wait_for(lambda: self.ipoc >= target or self.robot_stopped(),
                                     timeout=timeout_s):
                raise UserError(f"the robot did not reach cycle {target} within "
                                f"{timeout_s:.0f} s (at {self.ipoc}); see the service logs")
        if self.robot_stopped():
            raise UserError(self.robot_stopped())
        return self.ipoc


def _raise_interrupt(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


def _start_cell(host: Path, log_dir: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "services.cli", "launch", "--host", str(host),
           "--log-dir", str(log_dir)]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True, cwd=REPO)


def _stop_cell(launcher: subprocess.Popen) -> int:
    if launcher.poll() is None:
        os.killpg(launcher.pid, signal.SIGTERM)
        try:
            return launcher.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(launcher.pid, signal.SIGKILL)
            return launcher.wait(timeout=10)
    return launcher.returncode


def _train(bus: Bus, watch: Watch) -> TrainResult:
    for target, command, kw in (("sim", "nominal-car", {}), ("servo", "train", {})):
        reply = ask(bus, target, command, 10.0, **kw)
        if reply is None or not reply.ok:
            raise UserError(f"{target} refused {command}: "
                            f"{reply.message if reply else 'no answer'}")
    print("training the Jacobian (lamp and sparks on) ...", flush=True)
    last = [-1.0]

    def echo(line: str) -> None:
        pct = float(line.split("%")[0].split()[-1])
        if pct - last[0] >= 10.0 or pct >= 100.0:
            last[0] = pct
            print(line, flush=True)

    result = follow_training(bus, 900.0, echo=echo, abort=watch.robot_stopped)
    if result is None:
        raise UserError("training did not finish within 15 minutes; see the service logs")
    return result


def _servo(bus: Bus, watch: Watch, initial_error: list[float], cycles: int) -> int:
    reply = ask(bus, "sim", "new-car", 10.0, initial_error=list(initial_error))
    if reply is None or not reply.ok:
        raise UserError(f"sim-world refused the new car: {reply.message if reply else '?'}")
    watch.wait_cycles(25, 60.0)  # the camera workers pick up the new scene
    reply = ask(bus, "servo", "servo", 10.0)
    if reply is None or not reply.ok:
        raise UserError(f"fusion-servo refused to servo: {reply.message if reply else '?'}")
    start = watch.ipoc
    print(f"servoing from the initial error {list(initial_error)} (mm, rad) "
          f"for {cycles} cycles ...", flush=True)
    watch.wait_cycles(cycles + 2, max(60.0, cycles * 0.5))
    ask(bus, "servo", "hold", 10.0)
    return start


def summarize(watch: Watch, start_ipoc: int, cycles: int) -> dict:
    """Cycles to converge and the steady-state error from the servo's first cycle on."""
    ipocs = [i for i in sorted(watch.truth) if i > start_ipoc][:cycles]
    err = np.array([watch.truth[i] for i in ipocs]) if ipocs else np.zeros((0, 6))
    k = cycles_to_converge(err, TOLERANCE_MM_RAD, STAY_CYCLES) if len(err) else None
    steady = err[k:] if k is not None else err[-100:]
    rms = np.sqrt(np.mean(steady ** 2, axis=0)) if len(steady) else np.full(6, np.nan)
    return {"cycles": len(ipocs), "cycles_to_converge": k, "steady_rms": rms,
            "final_error": err[-1] if len(err) else np.full(6, np.nan)}


def _print_summary(s: dict, result: TrainResult, watch: Watch, record: Path) -> None:
    outliers = "?"
    if result.model_json:
        outliers = str(int(np.sum(json.loads(result.model_json).get("n_rejected", [[0]]))))
    k = s["cycles_to_converge"]
    print("\n== summary")
    print(f"cycles to converge : {k if k is not None else 'did not converge'} "
          f"(within 0.1 mm / 0.0002 rad on every DOF for {STAY_CYCLES} cycles; paper: < 20)")
    print("steady-state RMS   : " + ", ".join(
        f"{d} {v:.4f} mm" if i < 3 else f"{d} {v:.6f} rad" for i, (d, v) in
        enumerate(zip(DOFS, s["steady_rms"], strict=True))))
    print(f"training outliers  : {outliers} samples down-weighted by the robust fit")
    state = watch.last_state
    print(f"late cycles        : {state.delay if state else '?'} "
          f"(robot {state.status if state else '?'})")
    print(f"model              : {result.model_path or 'none'}")
    print(f"recording          : {record}")


def run(args: argparse.Namespace) -> int:
    """Run the demo; exit 0 when the servo converged."""
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    record = Path(args.record or REPO / "recordings" / f"demo-{stamp}.mcap").resolve()
    record.parent.mkdir(parents=True, exist_ok=True)
    config = Path(args.config).resolve()
    if not config.is_file():
        raise UserError(f"cell config {config} does not exist")
    work = Path(tempfile.mkdtemp(prefix="ibvs-demo-"))
    model = record.with_suffix(".model.json")
    port, cell = free_port(), f"demo{os.getpid()}"
    host = work / "demo-host.toml"
    host.write_text(host_file_text(port, cell, config, args, record, model))
    print(f"starting the cell on tcp/127.0.0.1:{port} (logs in {work / 'logs'}) ...", flush=True)
    signal.signal(signal.SIGTERM, _raise_interrupt)  # so the cell is stopped on the way out
    launcher = _start_cell(host, work / "logs")
    watch = Watch()
    try:
        with Bus(cell, "demo", BusConfig(connect=(f"tcp/127.0.0.1:{port}",)), alive=False) as bus:
            watch.attach(bus)
            if not bus.wait_for_alive(SERVICES, 90.0):
                missing = sorted(set(SERVICES) - bus.alive())
                raise UserError(f"services did not come up within 90 s: {missing}; "
                                f"see {work / 'logs'}")
            result = _train(bus, watch)
            print(f"training: {'model accepted' if result.ok else 'MODEL REJECTED'}: "
                  f"{result.message}", flush=True)
            if not result.ok:
                return 1
            start = _servo(bus, watch, args.initial_error, args.cycles)
    finally:
        code = _stop_cell(launcher)
        print(f"cell stopped (launcher exit {code})", flush=True)
    summary = summarize(watch, start, args.cycles)
    _print_summary(summary, result, watch, record)
    return 0 if summary["cycles_to_converge"] is not None else 1

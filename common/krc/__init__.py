"""The emulated KUKA controller (KRC-1 / RSI semantics), pure: no transport, no clock.

``KrcController`` holds the controller's rules, ``KrcConfig`` its settings,
``ArmResponse`` the arm's response and ``deadline_schedule``/``next_cycle`` the drift-free
realtime schedule. Drivers (the Zenoh robot-adapter, an RSI-over-UDP emulator) add the I/O.
"""

from common.krc.arm import ArmResponse, lag_gain
from common.krc.config import DEFAULT_START_POSE_MM_DEG, KrcConfig
from common.krc.controller import (
    RUNNING,
    STOPPED,
    CycleResult,
    KrcController,
    KrcCounters,
    RobotStateData,
    Verdict,
)
from common.krc.schedule import deadline_schedule, next_cycle

__all__ = [
    "DEFAULT_START_POSE_MM_DEG",
    "RUNNING",
    "STOPPED",
    "ArmResponse",
    "CycleResult",
    "KrcConfig",
    "KrcController",
    "KrcCounters",
    "RobotStateData",
    "Verdict",
    "deadline_schedule",
    "lag_gain",
    "next_cycle",
]

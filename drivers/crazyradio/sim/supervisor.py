"""Supervisor of the simulated firmware: flight states, watchdog, tumble, e-stop (reference §7.5, §9).

Sources: firmware ``supervisor.c``, ``supervisor_state_machine.c``, ``crtp_supervisor.c``,
``platform_defaults.h``. A Crazyflie 2.x needs no arming (``CONFIG_MOTORS_REQUIRE_ARMING`` is off,
so it auto-arms). The supervisor runs at 25 Hz.

* Watchdog on the age of the ACTIVE setpoint, effective while Flying / WarningLevelOut:
  > 500 ms -> WarningLevelOut (level out: roll = pitch = 0, yaw rate 0, thrust kept);
  > 2000 ms -> ExceptFreeFall -> Locked (motors off; only a reboot leaves Locked).
* "Flying" = some motor ratio above idle (0 on a CF2) within the last 2000 ms; Flying -> Landed
  when that stops; Landed -> Reset after 3000 ms -> pre-flight checks again.
* Tumble: acc.z < 0.5 g for > 1000 ms or < -0.2 g for > 100 ms (free fall, all |acc| < 0.1 g,
  resets the timer). Tumbled while Flying -> Crashed (motors off until a recovery command while
  upright); while WarningLevelOut -> Locked; on the ground it blocks the pre-flight checks.
* Emergency stop (supervisor command, legacy localization command, ``stabilizer.stop`` param, or a
  missed e-stop watchdog keep-alive > 1000 ms) -> Locked.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum

from groundstation.drivers.crazyradio.sim.commander import MODE_ABS, MODE_DISABLE, MODE_VELOCITY, Setpoint

WDT_STABILIZE_MS = 500
WDT_SHUTDOWN_MS = 2000
FLYING_HOLD_MS = 2000
LANDING_TIMEOUT_MS = 3000
ESTOP_WATCHDOG_MS = 1000
TUMBLE_UPSIDE_DOWN_G, TUMBLE_UPSIDE_DOWN_MS = -0.2, 100
TUMBLE_TILTED_G, TUMBLE_TILTED_MS = 0.5, 1000
FREE_FALL_G = 0.1
UPDATE_PERIOD_MS = 40  # 25 Hz


class FlightState(Enum):
    PRE_FLIGHT_CHECKS_NOT_PASSED = "PreFlChecksNotPassed"
    PRE_FLIGHT_CHECKS_PASSED = "PreFlChecksPassed"
    READY_TO_FLY = "ReadyToFly"
    FLYING = "Flying"
    LANDED = "Landed"
    RESET = "Reset"
    WARNING_LEVEL_OUT = "WarningLevelOut"
    EXCEPT_FREE_FALL = "ExceptFreeFall"
    LOCKED = "Locked"
    CRASHED = "Crashed"


CAN_FLY = {FlightState.READY_TO_FLY, FlightState.FLYING, FlightState.WARNING_LEVEL_OUT,
           FlightState.LANDED}

# supervisor.info bits (crtp_supervisor.c)
BIT_CAN_BE_ARMED, BIT_IS_ARMED, BIT_AUTO_ARMED, BIT_CAN_FLY, BIT_IS_FLYING = 0, 1, 2, 3, 4
BIT_TUMBLED, BIT_LOCKED, BIT_CRASHED, BIT_HL_ACTIVE, BIT_HL_FINISHED, BIT_HL_DISABLED = 5, 6, 7, 8, 9, 10


@dataclass(frozen=True)
class SupervisorEvent:
    """A state change, for the simulator's console and the tests."""

    time_ms: int
    old: FlightState
    new: FlightState
    reason: str


class Supervisor:
    """Boot state of the flight supervisor (survives reconnects)."""

    def __init__(self, tumble_check: bool = True) -> None:
        self.state = FlightState.PRE_FLIGHT_CHECKS_NOT_PASSED
        self._filtered: tuple = (None, None, None)  # filter_setpoint's last (input, state, output)
        self.tumble_check = tumble_check
        self.tumbled = False
        self._tilt_since_ms: int | None = None
        self._upside_down_since_ms: int | None = None
        self._last_motor_ms: int | None = None
        self._landed_since_ms = 0
        self._estop = False
        self._estop_reason = ""
        self._estop_watchdog_ms: int | None = None
        self.events: list[SupervisorEvent] = []

    # ------------------------------------------------------------------ commands

    def emergency_stop(self, reason: str) -> None:
        if not self._estop:
            self._estop = True
            self._estop_reason = reason

    def estop_keepalive(self, now_ms: int) -> None:
        self._estop_watchdog_ms = now_ms

    def recover(self, now_ms: int) -> bool:
        """Crash recovery: succeeds only when crashed and upright again."""
        if self.state is FlightState.CRASHED and not self.tumbled:
            self._go(FlightState.PRE_FLIGHT_CHECKS_NOT_PASSED, now_ms, "crash recovery")
            return True
        return False

    @property
    def is_armed(self) -> bool:
        return self.state in CAN_FLY or self.state is FlightState.PRE_FLIGHT_CHECKS_PASSED

    @property
    def state(self) -> FlightState:
        """The supervisor's state (``supervisor.info`` bits, the firmware's ``supervisorState``)."""
        return self._state

    @state.setter
    def state(self, new: FlightState) -> None:
        self._state = new
        # read every 2 ms by the firmware's loops; an enum's set membership is not free
        self._can_fly = new in CAN_FLY
        self._is_flying = new in (FlightState.FLYING, FlightState.WARNING_LEVEL_OUT)

    @property
    def can_fly(self) -> bool:
        return self._can_fly

    @property
    def is_flying(self) -> bool:
        return self._is_flying

    @property
    def locked(self) -> bool:
        return self.state in (FlightState.LOCKED, FlightState.EXCEPT_FREE_FALL)

    @property
    def crashed(self) -> bool:
        return self.state is FlightState.CRASHED

    def info_bits(self, hl_active: bool = False) -> int:
        bits = 0
        if self.state not in (FlightState.LOCKED, FlightState.CRASHED):
            bits |= 1 << BIT_CAN_BE_ARMED
        if self.is_armed:
            bits |= (1 << BIT_IS_ARMED) | (1 << BIT_AUTO_ARMED)
        if self.can_fly:
            bits |= 1 << BIT_CAN_FLY
        if self.is_flying:
            bits |= 1 << BIT_IS_FLYING
        if self.tumbled:
            bits |= 1 << BIT_TUMBLED
        if self.locked:
            bits |= 1 << BIT_LOCKED
        if self.crashed:
            bits |= 1 << BIT_CRASHED
        bits |= 1 << (BIT_HL_ACTIVE if hl_active else BIT_HL_FINISHED)
        return bits & ~(1 << BIT_CAN_BE_ARMED)  # a CF2 auto-arms: "can be armed" is not reported

    # ------------------------------------------------------------------ 25 Hz update

    def _go(self, new: FlightState, now_ms: int, reason: str) -> None:
        if new is not self.state:
            self.events.append(SupervisorEvent(now_ms, self.state, new, reason))
            self.state = new
            if new is FlightState.LANDED:
                self._landed_since_ms = now_ms

    def _update_tumble(self, acc_g: tuple[float, float, float], now_ms: int) -> None:
        ax, ay, az = acc_g
        if not self.tumble_check:
            self.tumbled = False
            return
        if abs(ax) < FREE_FALL_G and abs(ay) < FREE_FALL_G and abs(az) < FREE_FALL_G:
            self._tilt_since_ms = self._upside_down_since_ms = None
            self.tumbled = False
            return
        if az < TUMBLE_TILTED_G:
            self._tilt_since_ms = now_ms if self._tilt_since_ms is None else self._tilt_since_ms
        else:
            self._tilt_since_ms = None
        if az < TUMBLE_UPSIDE_DOWN_G:
            self._upside_down_since_ms = (now_ms if self._upside_down_since_ms is None
                                          else self._upside_down_since_ms)
        else:
            self._upside_down_since_ms = None
        self.tumbled = bool(
            (self._tilt_since_ms is not None and now_ms - self._tilt_since_ms > TUMBLE_TILTED_MS)
            or (self._upside_down_since_ms is not None
                and now_ms - self._upside_down_since_ms > TUMBLE_UPSIDE_DOWN_MS))

    def update(self, now_ms: int, setpoint_age_ms: int, motors_running: bool,
               acc_g: tuple[float, float, float]) -> None:
        """One 25 Hz supervisor tick."""
        self._update_tumble(acc_g, now_ms)
        if motors_running:
            self._last_motor_ms = now_ms
        recently_flying = (self._last_motor_ms is not None
                           and now_ms - self._last_motor_ms <= FLYING_HOLD_MS)
        if (self._estop_watchdog_ms is not None
                and now_ms - self._estop_watchdog_ms > ESTOP_WATCHDOG_MS):
            self.emergency_stop("e-stop watchdog expired")
        s = self.state
        if s in (FlightState.LOCKED, FlightState.CRASHED):
            return
        if s is FlightState.EXCEPT_FREE_FALL:
            self._go(FlightState.LOCKED, now_ms, "motors stopped; reboot required")
            return
        if self._estop and s is not FlightState.LANDED:
            self._go(FlightState.EXCEPT_FREE_FALL, now_ms, f"emergency stop ({self._estop_reason})")
            return
        if s is FlightState.PRE_FLIGHT_CHECKS_NOT_PASSED:
            if not self.tumbled:
                self._go(FlightState.PRE_FLIGHT_CHECKS_PASSED, now_ms, "pre-flight checks passed")
        elif s is FlightState.PRE_FLIGHT_CHECKS_PASSED:
            if self.tumbled:
                self._go(FlightState.PRE_FLIGHT_CHECKS_NOT_PASSED, now_ms, "tumbled on the ground")
            else:
                self._go(FlightState.READY_TO_FLY, now_ms, "auto-armed")
        elif s is FlightState.READY_TO_FLY:
            if motors_running:
                self._go(FlightState.FLYING, now_ms, "motors running")
        elif s is FlightState.FLYING:
            if self.tumbled:
                self._go(FlightState.CRASHED, now_ms, "tumbled while flying")
            elif setpoint_age_ms > WDT_STABILIZE_MS:
                self._go(FlightState.WARNING_LEVEL_OUT, now_ms,
                         f"no setpoint for {setpoint_age_ms} ms: levelling out")
            elif not recently_flying:
                self._go(FlightState.LANDED, now_ms, "no thrust for 2 s")
        elif s is FlightState.WARNING_LEVEL_OUT:
            if self.tumbled:
                self._go(FlightState.EXCEPT_FREE_FALL, now_ms, "tumbled while levelling out")
            elif setpoint_age_ms > WDT_SHUTDOWN_MS:
                self._go(FlightState.EXCEPT_FREE_FALL, now_ms,
                         f"no setpoint for {setpoint_age_ms} ms: shutting down")
            elif setpoint_age_ms <= WDT_STABILIZE_MS:
                self._go(FlightState.FLYING, now_ms, "setpoints resumed")
        elif s is FlightState.LANDED:
            if motors_running:
                if self._estop:
                    self._go(FlightState.EXCEPT_FREE_FALL, now_ms, "emergency stop")
                else:
                    self._go(FlightState.FLYING, now_ms, "thrust resumed")
            elif now_ms - self._landed_since_ms > LANDING_TIMEOUT_MS:
                self._go(FlightState.RESET, now_ms, "landing timeout")
        elif s is FlightState.RESET:
            self._go(FlightState.PRE_FLIGHT_CHECKS_NOT_PASSED, now_ms, "reset")

    # ------------------------------------------------------------------ effect on the setpoint

    def filter_setpoint(self, sp: Setpoint) -> Setpoint:
        """What the stabilizer uses: zeroed while the drone cannot fly, levelled in
        WarningLevelOut (thrust kept from the last setpoint)."""
        if sp is self._filtered[0] and self._state is self._filtered[1]:
            return self._filtered[2]  # the same setpoint in the same state (2 ms later): the same result
        out = self._filter(sp)
        self._filtered = (sp, self._state, out)
        return out

    def _filter(self, sp: Setpoint) -> Setpoint:
        if self._state is FlightState.WARNING_LEVEL_OUT:
            return replace(sp, roll_deg=0.0, pitch_deg=0.0, yaw_rate_dps=0.0,
                           mode=(MODE_DISABLE, MODE_DISABLE, MODE_DISABLE, MODE_ABS, MODE_ABS,
                                 MODE_VELOCITY))
        if not self.can_fly:
            return replace(sp, roll_deg=0.0, pitch_deg=0.0, yaw_rate_dps=0.0, thrust=0.0)
        return sp

    @property
    def motors_allowed(self) -> bool:
        return self._can_fly

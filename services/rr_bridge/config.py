"""Configuration of the Robot Raconteur bridge (read once, in `__main__`)."""

from __future__ import annotations

from dataclasses import dataclass

from shared.robot_endpoint import LEASE_TIMEOUT_S, RATE_HZ, WATCHDOG_TIMEOUT_S


@dataclass(frozen=True)
class BridgeConfig:
    """One bridge process: which RR service, which limb, and its safety numbers."""

    # Robot Raconteur URL of the arm's service, e.g. rr+tcp://host:58654?service=Baxter
    url: str
    # Key namespace flextrack/<robot_id>/ this arm is served under.
    robot_id: str = "baxter"
    # Which Baxter limb the 7-joint commands go to (its own URDF description and limits).
    limb: str = "left"
    # Command/measurement rate, Hz: Baxter's joint command rate and the protocol's.
    rate_hz: float = RATE_HZ
    # Hold the last setpoint after this long without a command, s (Baxter's own timeout).
    watchdog_timeout_s: float = WATCHDOG_TIMEOUT_S
    # Command lease (one commander at a time): a holder silent this long loses it, s. Five
    # watchdog timeouts: the arm already holds still; the holder's liveliness token ends
    # the lease at once when it stops or dies (shared/command_lease.py).
    lease_timeout_s: float = LEASE_TIMEOUT_S
    # Baxter's joint position speed ratio (0..1) set at connect. 1.0 because the bridge
    # already rate-limits every setpoint to the URDF velocity limits; a lower ratio would
    # add a second, unmodelled lag to what the learned models see.
    # baxter_rr_bridge sets it for BOTH arms. None: leave the ratio alone.
    position_mode_speed: float | None = 1.0
    # ...and sets this on exit, since the server cannot report the ratio it had: Baxter's
    # own default (baxter_interface limb.py `set_joint_position_speed`: 0.3).
    restore_position_speed: float = 0.3
    # The standard-robot path: the position-mode speed ratio the arm really moves at.
    # BaxterRobotRaconteurDriver (BaxterRobot.cs) selects POSITION_MODE and never sets it,
    # and Robot Raconteur cannot read it: Baxter's default 0.3, or what a baxter_rr bridge
    # left latched (1.0). The safety filter's velocity limit is scaled by it, so the setpoints
    # the bridge reports as applied are ones the arm can follow, and robot/info says so.
    driver_speed_ratio: float = 0.3
    # Call baxter_rr_bridge's setControlMode(0) at connect. Off: the server starts in
    # position mode, and the call resets BOTH arms' setpoints to their measured poses.
    set_position_mode: bool = False
    # Peak joint speed of the slow move `robot/reset` and trajectory starts use, rad/s.
    reset_speed: float = 0.3
    # reset/trajectory start is "at rest" when every joint is this close to its target, rad,
    # and slower than settle_velocity rad/s.
    settle_tolerance: float = 0.01
    settle_velocity: float = 0.02
    # Give up settling after this long, s (the reply then says the pose was not reached).
    settle_timeout_s: float = 5.0

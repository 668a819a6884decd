"""Configuration of the teleop resolved-velocity QP and its 100 Hz loop.

Read once at the CLI edge (`services.teleop.__main__`) and passed down; nothing here reads
the environment.
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.errors import ConfigError  # a TeleopConfig value outside its valid range


@dataclass(frozen=True)
class TeleopConfig:
    """Everything the QP and the tick loop need besides the arm and the input."""

    # QP cost, paper eq. (qp) ----------------------------------------------------------------
    eps_r: float = 1e-3  # price of scaling the angular command down, (rad/s)^2: small next to
    # |omega_d|^2 so an infeasible rotation is slowed down rather than distorted
    eps_p: float = 1e-3  # price of scaling the linear command down, (m/s)^2, same reasoning
    qdot_damping: float = 1e-6  # weight on ||qdot||^2 (s^2 units fold in): picks the
    # minimum-norm joint velocity on the 7-DOF arm's null space and tames singularities
    # loop -----------------------------------------------------------------------------------
    rate_hz: float = 100.0  # the paper's 100 Hz setpoint rate; dt = 1 / rate_hz
    input_timeout_s: float = 0.1  # no twist for this long means the stream is lost: v_d = 0
    catch_up_ticks: int = 25  # after a stall (a host that did not run us), make up to this many
    # missed ticks at once, each integrating one dt of the newest twist: q_d then covers the
    # time that passed, and with no gap in it the robot need not hold. Its reference runs
    # L + D = 29 ticks behind (teleop chain, docs/protocol.md), so samples made up within
    # 250 ms still arrive before they are played; a longer stall skips its ticks.
    max_linear_speed: float = 0.25  # m/s, commanded linear speed is clipped to this norm
    max_angular_speed: float = 1.0  # rad/s, commanded angular speed is clipped to this norm
    # orientation hold, the paper's h_E(q) = 0 -------------------------------------------------
    hold_orientation: bool = False  # keep the tool orientation of the start pose fixed
    orientation_gain: float = 5.0  # 1/s, K_o in J_omega qdot = K_o * orientation error:
    # drift back to the held orientation decays like exp(-K_o t)
    max_orientation_correction: float = 0.5  # rad/s, caps K_o * error after a large offset
    # joint limits, the paper's h_I(q) > 0 ----------------------------------------------------
    limit_margin: float = 0.02  # rad kept free at each end of every joint range
    damper_gain: float = 5.0  # 1/s, velocity damper qdot >= -gain (q - lower - margin); gain *
    # dt <= 1 keeps the discrete integration from ever crossing lower + margin
    velocity_scale: float = 0.5  # fraction of the URDF velocity limit teleop may use: leaves
    # headroom for the feedback and feedforward terms added downstream
    # solver ---------------------------------------------------------------------------------
    max_iter: int = 50  # Clarabel iteration cap: bounds the worst-case solve time per tick
    time_limit_s: float | None = None  # optional Clarabel wall-time cap per solve, s. Off by
    # default: wall time measures machine load, not the problem (with 8 ms on a loaded 2-core
    # box ~1 % of ticks became zero-velocity stutters in q_d); max_iter bounds the work instead

    @property
    def dt(self) -> float:
        """Tick period, s."""
        return 1.0 / self.rate_hz

    def __post_init__(self) -> None:
        positive = {
            "rate_hz": self.rate_hz,
            "input_timeout_s": self.input_timeout_s,
            "max_linear_speed": self.max_linear_speed,
            "max_angular_speed": self.max_angular_speed,
            "velocity_scale": self.velocity_scale,
            "time_limit_s": 1.0 if self.time_limit_s is None else self.time_limit_s,
        }
        for name, value in positive.items():
            if not value > 0:
                raise ConfigError(f"TeleopConfig.{name} must be > 0, got {value}")
        for name in ("eps_r", "eps_p", "qdot_damping", "orientation_gain", "limit_margin"):
            if getattr(self, name) < 0:
                raise ConfigError(f"TeleopConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.catch_up_ticks < 1:
            raise ConfigError(
                f"TeleopConfig.catch_up_ticks must be >= 1, got {self.catch_up_ticks}"
            )
        if self.max_iter < 1:
            raise ConfigError(f"TeleopConfig.max_iter must be >= 1, got {self.max_iter}")
        if not 0 < self.damper_gain * self.dt <= 1:
            raise ConfigError(
                f"TeleopConfig.damper_gain must be in (0, rate_hz={self.rate_hz}] 1/s so one tick "
                f"never crosses the limit margin, got {self.damper_gain}"
            )
        if self.velocity_scale > 1:
            raise ConfigError(
                f"TeleopConfig.velocity_scale must be <= 1, got {self.velocity_scale}"
            )

"""Every parameter of the series-elastic Baxter arm emulator, in one dataclass, and its two
plant profiles.

Joint-indexed tuples follow `ArmDescription.joint_names`: S0, S1, E0, E1, W0, W1, W2.

    EmulatorConfig()                  # the `baxter` profile: behaves like the real arm
    plant_config("ideal")             # the earlier, nearly linear and repeatable plant
    plant_config("baxter", seed=3)    # any field can be overridden

Each field's comment says where its value comes from: **published** (with the source) or
**chosen** (with the reason). `SOURCES` carries the same tags in machine-readable form and is
reported in `RobotInfo.parameters["sources"]`. Sources cited:

- [RPI]   github.com/rpiRobotics/baxter-arm-dynamic-model (spring stiffness, link friction)
- [SDK]   Rethink Robotics SDK wiki: Arm Control Overview (command path timing, 1 kHz loop,
          100 Hz state), Arm Control Modes (0.2 s command timeout), Gravity Compensation
          (KDL gravity model + S1 spring model; in position mode the commanded effort is an
          integral effort), baxter_interface Limb.set_joint_position_speed (speed ratio,
          default 0.3) and the joint velocity limits of the URDF (1.5 / 4.0 rad/s)
- [SEA]   baxter_core_msgs/SEAJointState.msg (hysteresis_model_effort: "spring joint
          hysteresis", crosstalk_model_effort)
- [BRIDGE] github.com/rpiRobotics/baxter_rr_bridge scripts/jointcontroller_host.py: reads
          and commands in two free-running loops `t1 = time(); work; while time() - t1 <
          0.01: sleep(0.001)` (period 10 ms plus up to one sleep quantum)
- [ROS]   github.com/EduardoRosLab/Baxter_Dynamic_Model Dataset/*.csv (real Baxter left arm):
          every angle is a multiple of 2 pi / 16384 (14-bit), residual after a 9-sample cubic
          Savitzky-Golay fit 0.34-0.54 mrad per joint (Dataset/Test/square_ang_vel_torq.csv,
          measured here: 0.459 0.343 0.398 0.452 0.471 0.538 0.379 mrad); cycle-to-cycle
          scatter of periodic motions 0.6-8 mrad (issue 10)
"""

from __future__ import annotations

import zlib
from dataclasses import asdict, dataclass, fields, replace

from shared.robot_endpoint import LEASE_TIMEOUT_S, RATE_HZ, WATCHDOG_TIMEOUT_S

Joint7 = tuple[float, float, float, float, float, float, float]
PLANTS = ("baxter", "ideal", "twin")
DEFAULT_PLANT = "baxter"


@dataclass(frozen=True)
class EmulatorConfig:
    """Configuration of one emulated arm (`SeaArm`) and its service. Defaults: `baxter`."""

    # Key-expression namespace of this robot: several emulators coexist with distinct ids.
    robot_id: str = "baxter"
    # Plant profile name (reported; `plant_config` builds the profiles).
    plant: str = DEFAULT_PLANT
    # Changed-arm variant on top of the profile (reported; services/robot_emulator/variants.py
    # builds them): "nominal", "payload-2kg", "unit-<seed>", "worn".
    variant: str = "nominal"
    # Physics (servo + spring + link) integration rate, Hz. Chosen: 500 Hz is the minimum
    # servo rate; the stiff terms are integrated implicitly (sea_arm.py), 1000 Hz changes
    # tracking errors by < 1 mrad.
    physics_hz: float = 500.0
    # Command/measurement rate of the outside world, Hz (published [SDK]: 100 Hz).
    rate_hz: float = RATE_HZ

    # --- spring and link ---------------------------------------------------------------
    # Torsion-spring stiffness, Nm/rad. Published [RPI].
    spring_stiffness: Joint7 = (843.0, 843.0, 843.0, 843.0, 250.0, 250.0, 250.0)
    # Structural damping of the spring, Nm s/rad. Chosen: a steel torsion spring is lightly
    # damped, a few % of critical at the link inertia.
    spring_damping: Joint7 = (2.0, 2.0, 1.0, 1.0, 0.2, 0.2, 0.05)
    # Link-side viscous friction, Nm s/rad. From [RPI]'s model, whose own code calls these
    # values a toy guess (not identified on the arm): a plausible order, not a measurement.
    link_viscous_friction: Joint7 = (7.0, 7.0, 5.0, 5.0, 3.0, 3.0, 3.0)
    # Spring hysteresis: an elasto-plastic (Jenkins) element in parallel with the spring,
    # torque limit Nm and the stiffness of its elastic part Nm/rad. Published that it exists
    # and is compensated [SEA]; magnitude not published. Chosen: 0.5 % of the spring torque
    # at full deflection of the effort limit (a few tenths of Nm), reached within 1 mrad.
    spring_hysteresis_torque: Joint7 = (0.25, 0.25, 0.25, 0.25, 0.08, 0.08, 0.08)
    spring_hysteresis_stiffness: Joint7 = (250.0, 250.0, 250.0, 250.0, 80.0, 80.0, 80.0)
    # Gear backlash (total play between motor and spring), rad. Not published for Baxter's
    # planetary gearboxes. Chosen: 0.05 deg (0.9 mrad), typical of precision planetary gears.
    gear_backlash: Joint7 = (9e-4, 9e-4, 9e-4, 9e-4, 9e-4, 9e-4, 9e-4)

    # --- motor side ----------------------------------------------------------------------
    # Rotor inertia reflected through the gearbox, kg m^2. Chosen: a ~3e-5 kg m^2 rotor
    # (100 W class) times a 100:1 ratio squared for the big joints, 5e-6 for the wrist.
    rotor_inertia: Joint7 = (0.3, 0.3, 0.3, 0.3, 0.05, 0.05, 0.05)
    # Motor-side viscous damping (bearings, back-EMF), Nm s/rad. Chosen.
    motor_damping: Joint7 = (0.5, 0.5, 0.5, 0.5, 0.1, 0.1, 0.1)
    # Motor-side Coulomb (gearbox) friction, Nm. Chosen: ~2 % of the effort limit.
    motor_coulomb_friction: Joint7 = (1.0, 1.0, 1.0, 1.0, 0.3, 0.3, 0.3)
    # Friction law. "stribeck": true stick-slip (velocity-level time stepping) with breakaway
    # torque `motor_static_friction` decaying to Coulomb over `stribeck_velocity`.
    # "smooth": Coulomb as F_c tanh(v / coulomb_velocity_scale), no stiction (ideal plant).
    friction_model: str = "stribeck"
    # Breakaway (static) gearbox friction, Nm. Chosen: 1.5x Coulomb, the usual ratio for
    # lubricated gears; it is what makes the arm stick at velocity reversals.
    motor_static_friction: Joint7 = (1.5, 1.5, 1.5, 1.5, 0.45, 0.45, 0.45)
    # Stribeck velocity, rad/s (link side). Chosen: 0.02 rad/s, typical of geared drives.
    stribeck_velocity: float = 0.02
    # Velocity scale of the smooth Coulomb model, rad/s (the "smooth" law only).
    coulomb_velocity_scale: float = 0.05
    # Friction drift between runs (temperature): every reset multiplies the friction of this
    # run by 1 + d, d an AR(1) sequence with this stationary std and run-to-run correlation.
    # Chosen: gear friction changes by tens of % from cold to warm; 8 % std with 0.9
    # correlation is a slow walk over a session of runs.
    friction_drift_std: float = 0.08
    friction_drift_correlation: float = 0.9

    # --- servo (position mode) -----------------------------------------------------------
    # Closed-loop bandwidth the motor-side PD servo is tuned for, Hz, at the home pose with
    # the link inertia it sees there. Chosen (calibration knob): Baxter's position mode is
    # sluggish; this sets the baseline tracking error (README numbers, paper Table I).
    servo_bandwidth_hz: Joint7 = (1.1, 1.1, 1.1, 1.1, 1.3, 1.3, 1.6)
    # Damping ratio of that tuning (< 1: the spring-link mode still rings a little). Chosen.
    servo_damping_ratio: float = 0.8
    # Integral action of position mode on the link-side error (published that it exists
    # [SDK]: "the integral effort applied achieving the goal positions"): I' = Ki (r - q),
    # clamped; tau_I = low-pass(I) at `integral_corner_hz`. The corner is chosen, not
    # published: the SDK page says the effort is low-passed but gives no corner; 0.2 Hz keeps
    # the windup filter slower than the 0.1-0.3 Hz paths' error, so it acts on the static
    # part. Ki = Kp 2 pi f_x, f_x = `integral_crossover_hz`, where the
    # integral's gain equals Kp. Chosen: 0.05 Hz, a ~3 s time constant that removes the static
    # error of gravity feedforward and payload within seconds of holding a pose (Rethink's
    # published static accuracy: 0.5 deg) while acting little at the 0.1-0.3 Hz of the
    # tracking studies; 0 disables it.
    integral_crossover_hz: float = 0.05
    integral_corner_hz: float = 0.2
    # Anti-windup clamp of the integral effort, as a fraction of the effort limit. Chosen.
    integral_limit_fraction: float = 0.2
    # Motor torque saturation as a multiple of the URDF effort limit (the URDF figure is a
    # continuous rating; short peaks above it are normal for geared servos). Chosen.
    torque_limit_scale: float = 2.0
    # Fraction by which the servo's gravity feedforward underestimates gravity (KDL + S1
    # spring model error [SDK]): g_hat = (1 - err) g_nominal(q). Chosen: 10 %.
    gravity_comp_error: float = 0.1
    # Where the gravity feedforward takes its angle from. "link": the measured link angle,
    # as the SDK's gravity compensation runs "irrespective of the controller" from the joint
    # state [SDK] (the real arm). "command": from the setpoint q_c (the ideal plant, as
    # before issue 23); on a flexible joint this adds a configuration-dependent stiffness of
    # +11-27 % of Kp on E0, E1, W1 that the real arm does not have.
    gravity_comp_input: str = "link"
    # Joint speed cap of (non-raw) position mode: the internal setpoint moves toward the
    # command at most speed_ratio x (1.5, 1.5, 1.5, 1.5, 4, 4, 4) rad/s [SDK]. The SDK's
    # default ratio is 0.3 (caps 0.45 rad/s S0-E1, 1.2 rad/s W0-W2). Chosen 1.0: the paper's
    # client is the RR bridge [BRIDGE], which exposes `setPositionModeSpeed` for exactly this
    # and whose 100 Hz setpoints are meant to be followed, not rate-limited. Measured peak
    # speeds of the study paths against the 0.3 caps (issue 23): sinusoid S0 1.39x, E0 1.35x
    # (W2 0.94 rad/s is 0.78x of its 1.2 rad/s cap); random S0 2.67x, S1 1.02x; Cartesian
    # square S1 1.62x, E1 2.88x. At 0.3 those joints' baseline errors would be set by the
    # rate limit (which no feedforward can undo) rather than by the joint's flexibility, the
    # effect the paper studies. 0 = no cap and linear interpolation of each command over
    # one tick (ideal plant).
    speed_ratio: float = 1.0

    # --- timing --------------------------------------------------------------------------
    # Whole ticks a command waits before the servo sees it / between the link moving and
    # the measurement leaving the robot (ideal plant: 1 and 1, which already makes the
    # 100 Hz plant non-causally-invertible, as the paper says of the real robot).
    command_delay_ticks: int = 0
    measurement_delay_ticks: int = 0
    # Robot-internal command path, s: published [SDK] 1.6 ms ROS publish + 1 ms to the 1 kHz
    # loop + 1 ms to the joint board + 1 ms back = 4.6 ms; plus a one-sided jitter drawn
    # U(0, 2 j) per command (mean j, std j / sqrt(3); chosen: a ROS hop on a loaded PC is
    # never faster than nominal).
    command_latency_s: float = 4.6e-3
    command_latency_jitter_s: float = 3e-4
    # The bridge's two free-running loops [BRIDGE]: period 10 ms plus up to one sleep
    # quantum (time.sleep(0.001) on Linux sleeps 1.05-1.1 ms: chosen 1.1 ms). 0 disables the
    # loops (commands act directly, the state is read at the tick).
    bridge_period_s: float = 0.01
    bridge_sleep_quantum_s: float = 1.1e-3
    # The robot publishes its joint states at 100 Hz [SDK] on its own clock; the published
    # sample is this old when it leaves the joint board (published [SDK]: 1 ms).
    state_latency_s: float = 1e-3

    # --- sensing -------------------------------------------------------------------------
    # Link-encoder resolution, bits per revolution. Published [ROS]: 14 (2 pi / 16384 rad).
    # 0 = unquantised.
    encoder_bits: int = 14
    # High-frequency position noise before quantisation, rad. Chosen to reproduce [ROS]'s
    # 0.34-0.54 mrad Savitzky-Golay residual: a 9-sample cubic fit leaves 0.86 of white
    # noise, so 0.5 mrad std (plus quantisation) measures 0.45 mrad.
    noise_std: float = 5e-4
    # Noise on the measured link velocity, rad/s. Chosen.
    velocity_noise_std: float = 5e-3
    # Extra mass at the gripper, kg: the servo's gravity model does not know about it
    # (payload sag). Chosen: 0.3 kg, gripper fingers and cabling missing from the KDL model.
    payload_kg: float = 0.3
    # Seed of the generator behind noise, drift and loop phases. The whole sequence of runs
    # is reproducible from it. None: derived from the robot id (`seed_for_robot`), so two
    # emulators of one collection never play the same noise and drift streams.
    seed: int | None = None
    # Reset like the real arm: move to the start pose under position mode (speed cap, servo,
    # integral and all) and start the run once every joint is within `reset_tolerance_rad`
    # of it or after `reset_timeout_s`, as baxter_interface's move_to_joint_positions does
    # (threshold 0.008726646 rad, timeout 15 s): the run starts with the integral effort and
    # the motor where that move left them, so it has the start transient of the real arm.
    # False: start at rest in the converged equilibrium of q0 (ideal plant).
    reset_motion: bool = True
    reset_tolerance_rad: float = 0.008726646
    reset_timeout_s: float = 15.0
    # Reseed that generator at every reset (ideal plant: every repeat is bit-identical). The
    # baxter plant keeps drawing from one stream, so a repeat after a reset differs.
    reseed_on_reset: bool = False

    # --- limits and service --------------------------------------------------------------
    # Joint-limit stops: a stiff spring-damper acts within this margin inside each limit, so
    # the link decelerates before the hard end stop at the URDF limit, rad. Chosen.
    limit_stop_margin: float = 0.03
    # Stiffness of the limit stops, Nm/rad. Chosen.
    limit_stop_stiffness: float = 5000.0
    # Damping of the limit stops, Nm s/rad. Chosen.
    limit_stop_damping: float = 50.0
    # Real-time mode: hold the last position when no command arrives for this long, s
    # (published [SDK]: Baxter's joint command timeout is 0.2 s).
    watchdog_timeout_s: float = WATCHDOG_TIMEOUT_S
    # Command lease (one commander at a time): a holder silent this long loses it, s. Five
    # watchdog timeouts: the arm already holds still; the holder's liveliness token ends
    # the lease at once when it stops or dies (shared/command_lease.py).
    lease_timeout_s: float = LEASE_TIMEOUT_S
    # Open the PyBullet GUI instead of DIRECT (one GUI per process).
    gui: bool = False

    def __post_init__(self) -> None:
        if self.plant not in PLANTS:
            raise ValueError(f"plant must be one of {PLANTS}, got {self.plant!r}")
        if self.physics_hz < 500:
            raise ValueError(f"physics_hz must be >= 500 (servo rate), got {self.physics_hz}")
        ratio = self.physics_hz / self.rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"physics_hz ({self.physics_hz}) must be an integer multiple of rate_hz "
                f"({self.rate_hz})"
            )
        for name in ("command_delay_ticks", "measurement_delay_ticks", "encoder_bits"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        nonneg = (
            "noise_std", "velocity_noise_std", "payload_kg", "watchdog_timeout_s",
            "speed_ratio", "integral_crossover_hz", "friction_drift_std", "command_latency_s",
            "command_latency_jitter_s", "bridge_period_s", "bridge_sleep_quantum_s",
            "state_latency_s",
        )  # fmt: skip
        for name in nonneg:
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.friction_drift_correlation < 1.0:
            raise ValueError("friction_drift_correlation must be in [0, 1)")
        if not 0.0 <= self.gravity_comp_error < 1.0:
            raise ValueError(f"gravity_comp_error must be in [0, 1), got {self.gravity_comp_error}")
        if self.gravity_comp_input not in ("link", "command"):
            raise ValueError(
                f"gravity_comp_input must be 'link' or 'command', got {self.gravity_comp_input!r}"
            )
        if not (self.reset_tolerance_rad > 0 and self.reset_timeout_s >= 0):
            raise ValueError("reset_tolerance_rad must be > 0 and reset_timeout_s >= 0")
        if self.friction_model not in ("stribeck", "smooth"):
            raise ValueError(
                f"friction_model must be 'stribeck' or 'smooth', got {self.friction_model!r}"
            )
        if self.bridge_period_s > 0 and self.command_latency_s + self.state_latency_s > 0.05:
            raise ValueError("command + state latency above 50 ms is not a Baxter")
        for name, value in asdict(self).items():
            if isinstance(value, tuple) and len(value) != 7:
                raise ValueError(f"{name} needs 7 values (one per joint), got {len(value)}")

    @property
    def generator_seed(self) -> int:
        """The seed the emulator draws from: `seed`, or the robot id's own."""
        return seed_for_robot(self.robot_id) if self.seed is None else self.seed

    @property
    def substeps(self) -> int:
        """Physics steps per 100 Hz tick."""
        return round(self.physics_hz / self.rate_hz)

    def parameters(self) -> dict:
        """Every model parameter as plain str -> number/str/list (for RobotInfo), plus the
        source tag of each (`sources`)."""
        out: dict = {}
        for name, value in asdict(self).items():
            out[name] = list(value) if isinstance(value, tuple) else value
        out["seed"] = self.generator_seed
        out["sources"] = dict(SOURCES)
        return out


# The earlier plant (before issue 10): smooth friction, no backlash, hysteresis, integral
# action, speed cap, bridge loops or quantisation, whole-tick delays, repeatable runs.
IDEAL_OVERRIDES: dict = {
    "plant": "ideal",
    "spring_hysteresis_torque": (0.0,) * 7,
    "gear_backlash": (0.0,) * 7,
    "friction_model": "smooth",
    "friction_drift_std": 0.0,
    "integral_crossover_hz": 0.0,
    "gravity_comp_input": "command",
    "reset_motion": False,
    "speed_ratio": 0.0,
    "command_delay_ticks": 1,
    "measurement_delay_ticks": 1,
    "command_latency_s": 0.0,
    "command_latency_jitter_s": 0.0,
    "bridge_period_s": 0.0,
    "state_latency_s": 0.0,
    "encoder_bits": 0,
    "noise_std": 2e-4,
    "payload_kg": 0.0,
    "reseed_on_reset": True,
}


# The diagnostic twin of `baxter` (issue 23): the same physics with everything that makes two
# runs of one command differ switched off (the bridge's free-running loops and the command
# path's jitter, sensor noise and quantisation, friction drift, the start transient of the
# reset move), so what robot ILC reaches on it is the plant's true ceiling for a fixed
# feedforward: what is left there is not noise.
TWIN_OVERRIDES: dict = {
    "plant": "twin",
    "bridge_period_s": 0.0,
    "command_latency_jitter_s": 0.0,
    "encoder_bits": 0,
    "noise_std": 0.0,
    "velocity_noise_std": 0.0,
    "friction_drift_std": 0.0,
    "reset_motion": False,
    "reseed_on_reset": True,
}


def seed_for_robot(robot_id: str) -> int:
    """The default generator seed of an emulator: stable per robot id, distinct between ids
    ("baxter" and "baxter-2" of one collection draw different noise and drift)."""
    return zlib.crc32(robot_id.encode()) & 0x7FFFFFFF


def plant_config(plant: str = DEFAULT_PLANT, **overrides) -> EmulatorConfig:
    """The named plant profile with `overrides` applied (`ValueError` on an unknown name)."""
    if plant not in PLANTS:
        raise ValueError(f"unknown plant {plant!r}; choose from {', '.join(PLANTS)}")
    profile = {"baxter": {}, "ideal": IDEAL_OVERRIDES, "twin": TWIN_OVERRIDES}[plant]
    return replace(EmulatorConfig(), **{**profile, **overrides})


_PUBLISHED = {
    "rate_hz": "published: Rethink SDK, 100 Hz joint command/state",
    "spring_stiffness": "published: rpiRobotics/baxter-arm-dynamic-model",
    "command_latency_s": "published: Rethink SDK Arm Control Overview (1.6 + 1 + 1 + 1 ms)",
    "state_latency_s": "published: Rethink SDK Arm Control Overview (1 ms back)",
    "bridge_period_s": "published: rpiRobotics/baxter_rr_bridge jointcontroller_host.py",
    "encoder_bits": "published: EduardoRosLab/Baxter_Dynamic_Model recordings, 2 pi / 16384",
    "integral_corner_hz": "chosen: the SDK says the integral effort is low-passed, not where",
    "link_viscous_friction": "chosen: rpiRobotics/baxter-arm-dynamic-model's own toy values",
    "gravity_comp_input": "published: Rethink SDK Gravity Compensation, from the joint state",
    "reset_tolerance_rad": "published: baxter_interface move_to_joint_positions threshold",
    "reset_timeout_s": "published: baxter_interface move_to_joint_positions timeout",
    "speed_ratio": "chosen: the RR bridge's setPositionModeSpeed; 0.3 rate-limits the paths",
    "watchdog_timeout_s": "published: Rethink SDK Arm Control Modes, 0.2 s",
    "noise_std": "chosen: reproduces the 0.34-0.54 mrad SG residual of the Baxter recordings",
    "integral_crossover_hz": "chosen: ~3 s time constant, meets the 0.5 deg static accuracy",
}
SOURCES: dict[str, str] = {
    f.name: _PUBLISHED.get(f.name, "chosen: see services/robot_emulator/config.py")
    for f in fields(EmulatorConfig)
    if f.name not in ("robot_id", "plant", "variant", "seed", "gui")
}

"""The series-elastic Baxter left arm: PyBullet rigid-body model + a compiled SEA integrator.

Pure simulation (no Zenoh). Per joint: motor (reflected rotor inertia, damping, gearbox
friction), gear play, torsion spring with hysteresis, link (PyBullet's M(q), C, g of the real
URDF, all 7 coupled, link viscous friction), and Baxter's position mode: a motor-side PD servo
with imperfect gravity feedforward and a leaky integral effort on the link error, the command
path through free-running loops, a speed cap, a quantised link encoder. The equations are in
services/robot_emulator/physics.py, every parameter with its source in config.py; the
`ideal` profile turns the non-ideal effects off.

    >>> with SeaArm(plant_config("baxter")) as sim:
    ...     sim.reset(sim.arm.home)
    ...     q, qd = sim.tick(sim.arm.home + 0.1)                 # one 100 Hz tick
    ...     Q, QD = sim.run(np.tile(sim.arm.home, (2500, 1)))   # a whole trajectory

Timing (tick k spans [k T, (k+1) T), T = 10 ms, in simulated time). The command sent at k T
reaches the servo when the bridge's free-running command loop next forwards it plus the
robot's internal command path (baxter), or after `command_delay_ticks` whole ticks (ideal).
The measurement returned for tick k is the state the robot published (100 Hz, its own phase)
before the bridge's free-running read loop last read it before (k+1) T: 0-20 ms old, so
some ticks repeat the previous sample and some samples are never seen, as on the real arm.

Non-repeatability comes from the physics: friction drifts from run to run, gear play and
hysteresis keep their state, the loop phases are new each run. Every draw comes from one
generator seeded by `config.generator_seed`, so the whole sequence of runs is reproducible.
"""

from __future__ import annotations

import math
import tempfile
from collections import deque
from pathlib import Path

import numpy as np
import pybullet as pb

from services.robot_emulator import physics as ph
from services.robot_emulator.config import EmulatorConfig
from shared.robot_description import TOOL_LINK, ArmDescription, load_arm, write_reduced_urdf

GRAVITY = 9.81  # m/s^2
_INERTIA_REFRESH_RAD = 0.02  # recompute M^-1 after this much motion (it varies slowly)
_BLOCK = 4096  # random draws generated at a time
_HISTORY_TICKS = 4  # substep states kept for stale measurements (>= 20 ms + delay ticks)
# Joint speed limits of position mode before the speed ratio, rad/s (S0-E1, W0-W2).
POSITION_MODE_MAX_SPEED = (1.5, 1.5, 1.5, 1.5, 4.0, 4.0, 4.0)


class SeaArm:
    """One emulated arm. Not thread-safe: the service guards it with a lock."""

    def __init__(self, config: EmulatorConfig | None = None, arm: ArmDescription | None = None):
        self.config = config or EmulatorConfig()
        self.arm = arm or load_arm()
        c = self.config
        self.dt = 1.0 / c.physics_hz  # s
        self.tick_s = 1.0 / c.rate_hz  # s
        self.substeps = c.substeps
        urdf = write_reduced_urdf(self.arm, Path(tempfile.gettempdir()) / "flextrack_urdf")
        self._clients: list[int] = []
        try:
            self._client, self._body, self._joints = self._load(urdf, c.gui, c.payload_kg)
            if c.payload_kg > 0:  # the servo's models are of the nominal arm, no payload
                self._model_client, self._model_body, _ = self._load(urdf, False, 0.0)
            else:
                self._model_client, self._model_body = self._client, self._body
        except Exception:
            self.close()
            raise

        self.K = np.array(c.spring_stiffness)
        self.tau_max = c.torque_limit_scale * self.arm.effort_limit
        self.Kp, self.Kd = self._tune_servo()
        w_I = 2 * np.pi * c.integral_corner_hz
        self.Ki = self.Kp * 2 * np.pi * c.integral_crossover_hz
        self._params = self._pack_parameters()
        self._step = self.encoder_step
        self._scalars = np.array(
            [self.dt, self.tick_s, 0.0, w_I, c.stribeck_velocity, c.coulomb_velocity_scale,
             1.0 if c.friction_model == "stribeck" else 0.0, c.limit_stop_stiffness,
             c.limit_stop_stiffness * self.dt + c.limit_stop_damping, 0.0],
            dtype=float,
        )  # fmt: skip
        self._seed_streams()
        self._drift = 0.0  # friction drift state (AR(1) over runs)
        self.run_count = 0
        self.reset(self.arm.home)
        self._warm_up()

    def _warm_up(self) -> None:
        """Load (or compile) the kernels now, on copies: the first real tick must not stall
        for it (a real-time loop would miss ticks)."""
        s, hist = self._s.copy(), self._hist_q.copy()
        n = self.arm.dof
        scalars = self._scalars.copy()
        empty_t, empty_q = np.empty(0), np.empty((0, n))
        out_q, out_qd = np.empty_like(self._out_q), np.empty_like(self._out_qd)
        A = np.eye(n)
        ph.integrate_tick(s, self._params, scalars, A, np.zeros(n), np.ones(n), 1.0,
                          empty_t, empty_q, empty_q, out_q, out_qd)  # fmt: skip
        ph.push_history(hist, out_q)
        ph.measure(hist, hist, 0, np.zeros((2, n)), 0.0, 0.0, self._step, self.arm.lower,
                   self.arm.upper, np.empty((2, n)))  # fmt: skip

    # construction ------------------------------------------------------------------------
    def _seed_streams(self) -> None:
        """Three independent streams from the one seed: run-level draws (drift, loop phases),
        loop timing, sensor noise. Timing and noise are drawn in blocks (speed)."""
        runs, timing, noise = np.random.SeedSequence(self.config.generator_seed).spawn(3)
        self._rng = np.random.default_rng(runs)
        self._timing_rng = np.random.default_rng(timing)
        self._noise_rng = np.random.default_rng(noise)
        self._noise_block = np.empty((0, 2, self.arm.dof))
        self._timing_block = np.empty(0)
        self._noise_i = self._timing_i = 0

    def _noise(self) -> np.ndarray:
        if self._noise_i >= len(self._noise_block):
            self._noise_block = self._noise_rng.standard_normal((_BLOCK, 2, self.arm.dof))
            self._noise_i = 0
        self._noise_i += 1
        return self._noise_block[self._noise_i - 1]

    def _uniform(self) -> float:
        """One U(0, 1) draw of the loop-timing stream."""
        if self._timing_i >= len(self._timing_block):
            self._timing_block = self._timing_rng.random(_BLOCK)
            self._timing_i = 0
        self._timing_i += 1
        return float(self._timing_block[self._timing_i - 1])

    def _load(self, urdf: Path, gui: bool, payload_kg: float) -> tuple[int, int, list[int]]:
        client = pb.connect(pb.GUI if gui else pb.DIRECT)
        if client < 0:
            raise RuntimeError("PyBullet could not connect (a GUI needs a display; drop --gui)")
        self._clients.append(client)
        body = pb.loadURDF(
            str(urdf), useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=client,
        )  # fmt: skip
        by_name = {}
        for j in range(pb.getNumJoints(body, physicsClientId=client)):
            info = pb.getJointInfo(body, j, physicsClientId=client)
            by_name[info[1].decode()] = j
            by_name["link:" + info[12].decode()] = j
        missing = [n for n in self.arm.joint_names if n not in by_name]
        if missing:
            raise RuntimeError(f"reduced URDF {urdf} lacks joints {missing}")
        joints = [by_name[n] for n in self.arm.joint_names]
        if payload_kg > 0:  # point mass at the gripper tip
            tool = by_name["link:" + TOOL_LINK]
            mass = pb.getDynamicsInfo(body, tool, physicsClientId=client)[0]
            pb.changeDynamics(body, tool, mass=mass + payload_kg, physicsClientId=client)
        pb.setGravity(0, 0, -GRAVITY, physicsClientId=client)
        return client, body, joints

    def _tune_servo(self) -> tuple[np.ndarray, np.ndarray]:
        """PD gains for the configured bandwidth w with the inertia J = J_m + M_ii(home)
        of the nominal arm (a servo is tuned without knowing the payload).

        Closed loop (rigid approximation) J s^2 + (Kd + B) s + Kp with B = B_m + B_l.
        If the plant's own damping B already exceeds 2 zeta w J (the wrist), Kd = 0 and
        Kp puts the slow real pole at -w: Kp = B w - J w^2.
        """
        c = self.config
        M = self._mass_matrix(self._model_client, self._model_body, self.arm.home)
        J = np.array(c.rotor_inertia) + np.diag(M)
        w = 2 * np.pi * np.array(c.servo_bandwidth_hz)
        B = np.array(c.motor_damping) + np.array(c.link_viscous_friction)
        underdamped = 2 * c.servo_damping_ratio * w * J >= B
        Kp = np.where(underdamped, J * w**2, B * w - J * w**2)
        Kd = np.where(underdamped, 2 * c.servo_damping_ratio * w * J - B, 0.0)
        return Kp, Kd

    def _pack_parameters(self) -> np.ndarray:
        c, n = self.config, self.arm.dof
        p = np.zeros((ph.PARAM_ROWS, n))
        p[ph.P_K], p[ph.P_D] = self.K, c.spring_damping
        p[ph.P_BL], p[ph.P_JM], p[ph.P_BM] = (
            c.link_viscous_friction,
            c.rotor_inertia,
            c.motor_damping,
        )
        p[ph.P_FC] = c.motor_coulomb_friction
        p[ph.P_FS] = (
            c.motor_static_friction if c.friction_model == "stribeck" else c.motor_coulomb_friction
        )
        p[ph.P_HH], p[ph.P_KH] = c.spring_hysteresis_torque, c.spring_hysteresis_stiffness
        p[ph.P_HALF] = 0.5 * np.array(c.gear_backlash)
        p[ph.P_KP], p[ph.P_KD], p[ph.P_KI] = self.Kp, self.Kd, self.Ki
        p[ph.P_IMAX] = c.integral_limit_fraction * self.arm.effort_limit
        p[ph.P_TMAX] = self.tau_max
        p[ph.P_LO] = self.arm.lower + c.limit_stop_margin
        p[ph.P_HI] = self.arm.upper - c.limit_stop_margin
        p[ph.P_LOWER], p[ph.P_UPPER] = self.arm.lower, self.arm.upper
        p[ph.P_VCAP] = c.speed_ratio * np.array(POSITION_MODE_MAX_SPEED)
        return p

    # models ------------------------------------------------------------------------------
    @staticmethod
    def _mass_matrix(client: int, body: int, q: np.ndarray) -> np.ndarray:
        return np.array(pb.calculateMassMatrix(body, list(map(float, q)), physicsClientId=client))

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torque g(q) of the simulated arm including the payload, Nm."""
        return self._inverse_dynamics(self._client, self._body, q)

    def nominal_gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torque of the arm the servo believes in (no payload), Nm."""
        return self._inverse_dynamics(self._model_client, self._model_body, q)

    def _inverse_dynamics(self, client: int, body: int, q: np.ndarray, qd=None) -> np.ndarray:
        zeros = [0.0] * self.arm.dof
        v = zeros if qd is None else np.asarray(qd, dtype=float).tolist()
        q = np.asarray(q, dtype=float).tolist()
        tau = pb.calculateInverseDynamics(body, q, v, zeros, physicsClientId=client)
        return np.array(tau)

    def _g_hat(self, q: np.ndarray) -> np.ndarray:
        """The servo's gravity feedforward at angle q (the link's or the command's), Nm."""
        return (1.0 - self.config.gravity_comp_error) * self.nominal_gravity(q)

    @property
    def _gravity_from_link(self) -> bool:
        return self.config.gravity_comp_input == "link"

    def parameters(self) -> dict:
        """Config plus derived servo gains: everything that defines the model."""
        params = self.config.parameters()
        params.update(
            servo_kp=self.Kp.tolist(), servo_kd=self.Kd.tolist(), servo_ki=self.Ki.tolist(),
            torque_limit=self.tau_max.tolist(),
            speed_cap=(self._params[ph.P_VCAP]).tolist(),
            encoder_step_rad=self.encoder_step, physics_dt=self.dt, substeps=self.substeps,
            urdf=Path(self.arm.urdf_path).name,
            source="spring K, link friction: github.com/rpiRobotics/baxter-arm-dynamic-model",
        )  # fmt: skip
        return params

    @property
    def encoder_step(self) -> float:
        """Quantisation step of the measured position, rad (0: none)."""
        bits = self.config.encoder_bits
        return 2 * np.pi / 2**bits if bits else 0.0

    # state -------------------------------------------------------------------------------
    def reset(self, q0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Start a new run at the command q0 (rad); returns the noise-free state (q, q').

        With `reset_motion` (baxter) the arm moves there under position mode from wherever
        the last run left it and the run starts once every joint is within the tolerance of
        q0 (or at the timeout), integral effort and motor as that move left them: the real
        arm's start transient. Otherwise (the first reset, the ideal plant) it rests where
        holding q0 leaves it, with no transient. Either way a new run starts: friction
        drifts, the loop phases are drawn anew (the ideal plant instead reseeds: identical
        runs), the tick clock restarts at 0.
        """
        q0 = self.arm.check_joint_vector(q0)
        if np.any(q0 < self.arm.lower) or np.any(q0 > self.arm.upper):
            raise ValueError(
                f"reset pose {np.round(q0, 4).tolist()} outside the joint limits "
                f"[{self.arm.lower.tolist()}, {self.arm.upper.tolist()}]"
            )
        c = self.config
        if c.reseed_on_reset:
            self._seed_streams()
        rng = self._rng
        rho = c.friction_drift_correlation
        self._drift = (
            rho * self._drift + np.sqrt(1 - rho**2) * c.friction_drift_std * rng.standard_normal()
        )
        self.friction_scale = max(0.2, 1.0 + self._drift)
        self.run_count += 1
        if c.reset_motion and hasattr(self, "_s"):
            self._move_to(q0)
            self._start_run(self._s, keep_history=True)
        else:
            self._start_run(self._rest_state(q0), keep_history=False)
        return self.true_state

    def _move_to(self, q0: np.ndarray) -> int:
        """Hold the command q0 until the measured arm is within tolerance (or the timeout),
        like baxter_interface's move_to_joint_positions; returns the ticks it took."""
        c = self.config
        tol = c.reset_tolerance_rad
        for k in range(max(1, round(c.reset_timeout_s * c.rate_hz))):
            q, _ = self.tick(q0)
            if np.max(np.abs(q - q0)) < tol:
                return k + 1
        return k + 1

    def _rest_state(self, q0: np.ndarray) -> np.ndarray:
        """The state matrix of the arm at rest holding q0 (static equilibrium)."""
        c, n = self.config, self.arm.dof
        g_hat = self._g_hat(q0)
        half = 0.5 * np.array(c.gear_backlash)
        z_prev = self._s[ph.Z] if hasattr(self, "_s") else np.zeros(n)  # the spring remembers
        z = np.clip(z_prev, -np.array(c.spring_hysteresis_torque), c.spring_hysteresis_torque)
        lo, hi = self._params[ph.P_LO], self._params[ph.P_HI]
        s = np.zeros((ph.STATE_ROWS, n))
        if c.integral_crossover_hz > 0:  # the integral has converged: no static error
            q = np.clip(q0, lo, hi)
            g = self.gravity(q)
            play = np.sign(g - z) * half
            tau_i = (g - g_hat) * (1 + self.Kp / self.K) - self.Kp * z / self.K + self.Kp * play
            imax = self._params[ph.P_IMAX]
            s[ph.TAU_I] = s[ph.I_RAW] = np.clip(tau_i, -imax, imax)
            q = np.clip(q0 - (tau_i - s[ph.TAU_I]) * (1 / self.Kp + 1 / self.K), lo, hi)
        else:
            q = q0.copy()
            for _ in range(8):  # fixed point of the static equilibrium (see physics.py)
                g = self.gravity(q)
                q = np.clip(
                    q0 - (g - g_hat) * (1 / self.Kp + 1 / self.K) - np.sign(g - z) * half, lo, hi
                )
                if self._gravity_from_link:
                    g_hat = self._g_hat(q)
        g = self.gravity(q)
        s[ph.Q] = q
        s[ph.TH] = q + (g - z) / self.K + np.sign(g - z) * half
        s[ph.Z] = z
        s[ph.REF] = s[ph.FROM] = s[ph.TO] = q0
        s[ph.GCUR] = s[ph.GFROM] = s[ph.GTO] = self._g_hat(q) if self._gravity_from_link else g_hat
        return s

    def _start_run(self, s: np.ndarray, keep_history: bool) -> None:
        """Make `s` the state of a new run: clocks, command queue, loop phases, and (unless
        the arm moved there itself) the measurement history."""
        c, n = self.config, self.arm.dof
        rng = self._rng
        self._s = s
        self._scalars[2] = 0.0  # time of the tick's start
        self._scalars[9] = -self.tick_s  # nothing being ramped
        self._events: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        if not keep_history:
            hist = (_HISTORY_TICKS + c.measurement_delay_ticks) * self.substeps + 1
            self._hist_q = np.tile(s[ph.Q], (hist, 1))
            self._hist_qd = np.zeros((hist, n))
        self._out_q = np.empty((self.substeps, n))
        self._out_qd = np.empty((self.substeps, n))
        self._meas = np.empty((2, n))
        self._A_pose: np.ndarray | None = None
        T = self.tick_s
        if c.bridge_period_s > 0:  # free-running loops: new phases every run
            self._cmd_loop_t = rng.uniform(0.0, c.bridge_period_s)
            self._read_loop_t = rng.uniform(0.0, c.bridge_period_s)  # its first pass
            self._read_last = self._read_loop_t - c.bridge_period_s
            self._publish_phase = rng.uniform(0.0, T)
        self._last_arrival = -np.inf
        self._last_index = None
        self.tick_count = 0

    @property
    def true_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Current noise-free, undelayed link state (q, q'), rad and rad/s."""
        return self._s[ph.Q].copy(), self._s[ph.QD].copy()

    @property
    def motor_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Current motor-side state (th, th'), rad and rad/s."""
        return self._s[ph.TH].copy(), self._s[ph.THD].copy()

    @property
    def internal_state(self) -> dict[str, np.ndarray]:
        """Servo setpoint r (rad), integral effort (Nm), hysteresis torque z (Nm)."""
        s = self._s
        return {
            "setpoint": s[ph.REF].copy(),
            "integral": s[ph.TAU_I].copy(),
            "hysteresis": s[ph.Z].copy(),
        }

    # stepping ----------------------------------------------------------------------------
    def tick(self, q_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Apply setpoint q_c (rad, already safety-filtered) and advance one tick.

        Returns the measured link position (rad) and velocity (rad/s) as the client reads
        them at the end of the tick: delayed, with sensor noise, quantised, within limits.
        """
        q_c = np.asarray(q_c, dtype=float)
        if q_c.shape != (self.arm.dof,) or not math.isfinite(q_c.sum()):
            raise ValueError(f"q_c must be {self.arm.dof} finite values, got {q_c!r}")
        T = self.tick_s
        t0 = self.tick_count * T
        t1 = t0 + T
        self._schedule(q_c, t0, t1)
        self._advance(t0)
        self.tick_count += 1
        return self._measure(t1)

    def run(self, q_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Play N x dof setpoints (one per tick); row i is the measurement after row i."""
        q_c = np.asarray(q_c, dtype=float)
        if q_c.ndim != 2 or q_c.shape[1] != self.arm.dof:
            raise ValueError(f"q_c must be N x {self.arm.dof}, got shape {q_c.shape}")
        Q = np.empty_like(q_c)
        QD = np.empty_like(q_c)
        for i in range(len(q_c)):
            Q[i], QD[i] = self.tick(q_c[i])
        return Q, QD

    def _schedule(self, q_c: np.ndarray, t0: float, t1: float) -> None:
        """Queue the command's arrival(s) at the servo (see the module docstring)."""
        c = self.config
        if c.bridge_period_s <= 0:
            self._queue(t0 + c.command_delay_ticks * self.tick_s + c.command_latency_s, q_c)
            return
        g_hat = None
        while self._cmd_loop_t < t1:  # every bridge command-loop pass forwards the newest
            if self._cmd_loop_t >= t0:
                # latency jitter: one-sided (a ROS hop is never faster than nominal)
                lat = c.command_latency_s + c.command_latency_jitter_s * 2.0 * self._uniform()
                if g_hat is None and not self._gravity_from_link:
                    g_hat = self._g_hat(q_c)
                self._queue(
                    self._cmd_loop_t + c.command_delay_ticks * self.tick_s + lat, q_c, g_hat
                )
            self._cmd_loop_t += c.bridge_period_s + c.bridge_sleep_quantum_s * self._uniform()

    def _queue(self, arrival: float, q_c: np.ndarray, g_hat: np.ndarray | None = None) -> None:
        arrival = max(arrival, self._last_arrival)  # one TCP stream: arrivals stay in order
        self._last_arrival = arrival
        if g_hat is None:  # link mode: the tick replaces it by g_hat(link angle)
            g_hat = np.zeros(self.arm.dof) if self._gravity_from_link else self._g_hat(q_c)
        self._events.append((arrival, q_c.copy(), g_hat))

    def _advance(self, t0: float) -> None:
        """One tick of physics: PyBullet's M^-1 and h at the tick's start, then the kernel."""
        s = self._s
        q, qd = s[ph.Q], s[ph.QD]
        if self._A_pose is None or np.max(np.abs(q - self._A_pose)) > _INERTIA_REFRESH_RAD:
            self._A = np.linalg.inv(self._mass_matrix(self._client, self._body, q))
            self._I_eff = 1.0 / np.diag(self._A)
            self._A_pose = q.copy()
        h = self._inverse_dynamics(self._client, self._body, q, qd)
        last_start = t0 + (self.substeps - 1) * self.dt + 1e-12
        arrived = []
        while self._events and self._events[0][0] <= last_start:
            arrived.append(self._events.popleft())
        n = self.arm.dof
        if arrived:
            ev_t = np.array([e[0] for e in arrived])
            ev_q = np.array([e[1] for e in arrived])
            ev_g = np.array([e[2] for e in arrived])
        else:
            ev_t, ev_q, ev_g = np.empty(0), np.empty((0, n)), np.empty((0, n))
        if self._gravity_from_link:  # the servo's gravity model reads the link's angle
            g_hat = self._g_hat(q)
            s[ph.GCUR] = s[ph.GFROM] = s[ph.GTO] = g_hat
            ev_g = np.empty_like(ev_q)
            ev_g[:] = g_hat
        self._scalars[2] = t0
        ph.integrate_tick(
            s, self._params, self._scalars, self._A, h, self._I_eff, self.friction_scale,
            ev_t, ev_q, ev_g, self._out_q, self._out_qd,
        )  # fmt: skip
        ph.push_history(self._hist_q, self._out_q)
        ph.push_history(self._hist_qd, self._out_qd)

    def _measure(self, t1: float) -> tuple[np.ndarray, np.ndarray]:
        """What the client reads at t1: the sample the robot published before the bridge's
        last read, noisy and quantised."""
        c, T = self.config, self.tick_s
        t_sample = t1 - c.measurement_delay_ticks * T
        if c.bridge_period_s > 0:
            while self._read_loop_t <= t1:
                self._read_last = self._read_loop_t
                self._read_loop_t += c.bridge_period_s + c.bridge_sleep_quantum_s * self._uniform()
            ph0 = self._publish_phase
            index = math.floor((self._read_last - ph0) / T)  # the robot's last publication
            if index == self._last_index:  # the bridge has nothing newer: an exact repeat
                return self._meas[0].copy(), self._meas[1].copy()
            self._last_index = index
            t_sample = min(t_sample, ph0 + index * T - c.state_latency_s)
        back = math.ceil((t1 - t_sample) / self.dt - 1e-9)
        out = self._meas
        ph.measure(
            self._hist_q, self._hist_qd, back, self._noise(), c.noise_std, c.velocity_noise_std,
            self._step, self.arm.lower, self.arm.upper, out,
        )  # fmt: skip
        return out[0].copy(), out[1].copy()

    # lifecycle ---------------------------------------------------------------------------
    def close(self) -> None:
        for client in self._clients:
            if pb.isConnected(client):
                pb.disconnect(client)
        self._clients.clear()

    def __enter__(self) -> SeaArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""The series-elastic Baxter left arm: PyBullet link dynamics + numpy motor/servo side.

Pure simulation (no Zenoh). Per joint i, with motor angle th, link angle q (rad):

    motor:  J_m th'' + B_m th' + F_c tanh(th'/v_s) + tau_s = tau_m
    spring: tau_s = K (th - q) + D (th' - q')
    link:   M(q) q'' + C(q, q') q' + g(q) + B_l q' = tau_s          (PyBullet, all 7 coupled)
    servo:  tau_m = sat(Kp (th_ref - th) - Kd th' + g_hat),  at physics_hz (>= 500 Hz)
            th_ref = q_c + g_hat / K,  g_hat = (1 - err) g_nominal(q_c)  (imperfect, 100 Hz)

The servo reference is interpolated linearly over each 10 ms tick (as a driver
interpolating setpoints does). The link is coupled through M(q) and C, so commanding one
joint visibly moves the others (paper Fig. 2). The stiff link-local terms (spring, link
friction, limit stops) act on the wrist's tiny inertia (W2: 5e-4 kg m^2), which an
explicit step cannot handle at 500 Hz; they are applied with a linearly implicit
prediction of the joint's own velocity (diagonal effective inertia, updated every tick).

    >>> with SeaArm(EmulatorConfig()) as sim:
    ...     sim.reset(sim.arm.home)
    ...     q, qd = sim.tick(sim.arm.home + 0.1)     # one 100 Hz tick
    ...     Q, QD = sim.run(np.tile(sim.arm.home, (2500, 1)))   # a whole trajectory
"""

from __future__ import annotations

import tempfile
from collections import deque
from pathlib import Path

import numpy as np
import pybullet as pb

from services.robot_emulator.config import EmulatorConfig
from shared.robot_description import TOOL_LINK, ArmDescription, load_arm, write_reduced_urdf

GRAVITY = 9.81  # m/s^2
_INERTIA_REFRESH_RAD = 0.02  # recompute the effective joint inertias after this much motion


class SeaArm:
    """One emulated arm. Not thread-safe: the service guards it with a lock."""

    def __init__(self, config: EmulatorConfig | None = None, arm: ArmDescription | None = None):
        self.config = config or EmulatorConfig()
        self.arm = arm or load_arm()
        c = self.config
        self.dt = 1.0 / c.physics_hz  # s
        self.substeps = c.substeps
        self._frac = np.arange(1, self.substeps + 1)[:, None] / self.substeps  # interpolation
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
        self.D = np.array(c.spring_damping)
        self.B_l = np.array(c.link_viscous_friction)
        self.J_m = np.array(c.rotor_inertia)
        self.B_m = np.array(c.motor_damping)
        self.F_c = np.array(c.motor_coulomb_friction)
        self.tau_max = c.torque_limit_scale * self.arm.effort_limit
        self.Kp, self.Kd = self._tune_servo()
        margin = c.limit_stop_margin
        self._stop_lo = self.arm.lower + margin
        self._stop_hi = self.arm.upper - margin
        self._W: np.ndarray | None = None  # linear map of the fast path, see _linear_map
        self._fresh_state = pb.saveState(physicsClientId=self._client)
        self.reset(self.arm.home)

    # construction ------------------------------------------------------------------------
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
        # Friction and damping are modelled explicitly below: switch PyBullet's own off.
        for link in range(-1, pb.getNumJoints(body, physicsClientId=client)):
            pb.changeDynamics(
                body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                physicsClientId=client,
            )  # fmt: skip
        if payload_kg > 0:  # point mass at the gripper tip
            tool = by_name["link:" + TOOL_LINK]
            mass = pb.getDynamicsInfo(body, tool, physicsClientId=client)[0]
            pb.changeDynamics(body, tool, mass=mass + payload_kg, physicsClientId=client)
        pb.setGravity(0, 0, -GRAVITY, physicsClientId=client)
        pb.setPhysicsEngineParameter(fixedTimeStep=self.dt, numSubSteps=0, physicsClientId=client)
        # Default velocity motors would hold the joints: disable them for torque control.
        pb.setJointMotorControlArray(
            body, joints, pb.VELOCITY_CONTROL, forces=[0.0] * len(joints), physicsClientId=client
        )
        return client, body, joints

    def _tune_servo(self) -> tuple[np.ndarray, np.ndarray]:
        """PD gains for the configured bandwidth w with the inertia J = J_m + M_ii(home)
        of the nominal arm (a servo is tuned without knowing the payload).

        Closed loop (rigid approximation) J s^2 + (Kd + B) s + Kp with B = B_m + B_l.
        If the plant's own damping B already exceeds 2 zeta w J (the wrist), Kd = 0 and
        Kp puts the slow real pole at -w: Kp = B w - J w^2.
        """
        c = self.config
        M = np.array(
            pb.calculateMassMatrix(
                self._model_body, self.arm.home.tolist(), physicsClientId=self._model_client
            )
        )
        J = self.J_m + np.diag(M)
        w = 2 * np.pi * np.array(c.servo_bandwidth_hz)
        B = self.B_m + self.B_l
        underdamped = 2 * c.servo_damping_ratio * w * J >= B
        Kp = np.where(underdamped, J * w**2, B * w - J * w**2)
        Kd = np.where(underdamped, 2 * c.servo_damping_ratio * w * J - B, 0.0)
        return Kp, Kd

    # models ------------------------------------------------------------------------------
    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torque g(q) of the simulated arm including the payload, Nm."""
        return self._inverse_gravity(self._client, self._body, q)

    def nominal_gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torque of the arm the servo believes in (no payload), Nm."""
        return self._inverse_gravity(self._model_client, self._model_body, q)

    def _inverse_gravity(self, client: int, body: int, q: np.ndarray) -> np.ndarray:
        zeros = [0.0] * self.arm.dof
        tau = pb.calculateInverseDynamics(
            body, np.asarray(q, dtype=float).tolist(), zeros, zeros, physicsClientId=client
        )
        return np.array(tau)

    def parameters(self) -> dict:
        """Config plus derived servo gains: everything that defines the model."""
        params = self.config.parameters()
        params.update(
            servo_kp=self.Kp.tolist(), servo_kd=self.Kd.tolist(),
            torque_limit=self.tau_max.tolist(),
            physics_dt=self.dt, substeps=self.substeps,
            urdf=Path(self.arm.urdf_path).name,
            source="spring K, link friction: github.com/rpiRobotics/baxter-arm-dynamic-model",
        )  # fmt: skip
        return params

    # state -------------------------------------------------------------------------------
    def reset(self, q0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rest where holding the command q0 (rad) leaves the arm, with no transient.

        The link settles off q0 by the static gravity-compensation error (a few mrad to a
        few cRad on the shoulder); the motor is pre-deflected so spring, servo and gravity
        are in equilibrium. Reseeds the noise, clears the delay lines and the tick counter.
        Returns the (noise-free) rest state (q, q').
        """
        q0 = self.arm.check_joint_vector(q0)
        if np.any(q0 < self.arm.lower) or np.any(q0 > self.arm.upper):
            raise ValueError(
                f"reset pose {np.round(q0, 4).tolist()} outside the joint limits "
                f"[{self.arm.lower.tolist()}, {self.arm.upper.tolist()}]"
            )
        c = self.config
        pb.restoreState(self._fresh_state, physicsClientId=self._client)
        g_hat = (1.0 - c.gravity_comp_error) * self.nominal_gravity(q0)
        q = q0.copy()
        for _ in range(8):  # fixed point: q = q0 - (g(q) - g_hat)(1/Kp + 1/K)
            q = q0 - (self.gravity(q) - g_hat) * (1.0 / self.Kp + 1.0 / self.K)
            q = np.clip(q, self._stop_lo, self._stop_hi)
        for j, value in zip(self._joints, q, strict=True):
            pb.resetJointState(self._body, j, float(value), 0.0, physicsClientId=self._client)
        self._q, self._qd = q, np.zeros_like(q)
        self._th = q + self.gravity(q) / self.K
        self._thd = np.zeros_like(q)
        self._u_prev = self.Kp * (q0 + g_hat / self.K) + g_hat
        self._commands: deque[np.ndarray] = deque([q0.copy()] * c.command_delay_ticks)
        self._measurements: deque[tuple[np.ndarray, np.ndarray]] = deque(
            [(q.copy(), np.zeros_like(q))] * c.measurement_delay_ticks
        )
        self._rng = np.random.default_rng(c.seed)
        self._W = None  # same state + same inputs -> same arithmetic
        self.tick_count = 0
        return q.copy(), np.zeros_like(q)

    @property
    def true_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Current noise-free, undelayed link state (q, q'), rad and rad/s."""
        return self._q.copy(), self._qd.copy()

    @property
    def motor_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Current motor-side state (th, th'), rad and rad/s."""
        return self._th.copy(), self._thd.copy()

    # stepping ----------------------------------------------------------------------------
    def tick(self, q_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Apply setpoint q_c (rad, already safety-filtered) and advance one tick.

        Returns the measured link position (rad) and velocity (rad/s) one tick later:
        delayed by `measurement_delay_ticks`, with sensor noise, clipped to the limits.
        """
        q_c = np.asarray(q_c, dtype=float)
        if q_c.shape != (self.arm.dof,) or not np.all(np.isfinite(q_c)):
            raise ValueError(f"q_c must be {self.arm.dof} finite values, got {q_c!r}")
        self._commands.append(q_c.copy())
        self._advance(self._commands.popleft())
        self.tick_count += 1
        self._measurements.append((self._q, self._qd))
        q, qd = self._measurements.popleft()
        c = self.config
        noise = self._rng.standard_normal((2, self.arm.dof))
        q_meas = np.clip(q + c.noise_std * noise[0], self.arm.lower, self.arm.upper)
        return q_meas, qd + c.velocity_noise_std * noise[1]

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

    def _advance(self, q_c: np.ndarray) -> None:
        """One tick of physics with the servo moving from the last setpoint to q_c."""
        c = self.config
        g_hat = (1.0 - c.gravity_comp_error) * self.nominal_gravity(q_c)
        u_end = self.Kp * (q_c + g_hat / self.K) + g_hat  # servo torque without feedback
        u_sub = self._u_prev + self._frac * (u_end - self._u_prev)
        self._u_prev = u_end

        # Implicit local terms: with the joint's own effective inertia I = 1/(M^-1)_ii
        # predict q' at the end of the step from everything the joint feels locally
        # (spring, damping, friction, the gravity the spring holds up) and evaluate the
        # stiff torques at that prediction (backward Euler, diagonal). I is refreshed when
        # the pose has moved by more than `_INERTIA_REFRESH_RAD` (it varies slowly).
        q, qd = self._q, self._qd
        if self._W is None or np.max(np.abs(q - self._W_pose)) > _INERTIA_REFRESH_RAD:
            M = pb.calculateMassMatrix(self._body, q.tolist(), physicsClientId=self._client)
            self._I_eff = 1.0 / np.diag(np.linalg.inv(np.array(M)))
            self._W, self._W_g = self._linear_map(self._I_eff)
            self._W_pose = q.copy()
        g_now = self.gravity(q)
        dist = np.minimum(q - self._stop_lo, self._stop_hi - q)
        if np.any(dist < 0.1 + 3.0 * np.abs(qd) / c.rate_hz):
            self._advance_exact(u_sub, self._I_eff, g_now)
        else:
            self._W[:, -1] = (self._W_g * g_now).ravel()
            self._advance_linear(u_sub, self._W)

    def _local_coefficients(self, I_eff: np.ndarray) -> tuple[np.ndarray, ...]:
        dt = self.dt
        KdtD = self.K * dt + self.D
        dtI = dt / I_eff
        inv_den = 1.0 / (1.0 + dtI * (KdtD + self.B_l))
        return KdtD, dtI, inv_den

    def _linear_map(self, I_eff: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """W (3 dof x (4 dof + 1)) with [tau_link; servo feedback; tau_s + B_m th'] =
        W @ [th, th', q, q', 1] away from the stops, and the gravity factor of its last
        column (W[:, -1] = factor * g(q))."""
        nj = self.arm.dof
        K, D, B_l = self.K, self.D, self.B_l
        KdtD, dtI, inv_den = self._local_coefficients(I_eff)
        c1 = dtI * inv_den  # d(q'_pred)/d(T0_net)
        a_s = 1.0 - KdtD * c1  # spring torque per unit T0 after the implicit correction
        a_l = 1.0 - (KdtD + B_l) * c1
        W = np.zeros((3 * nj, 4 * nj + 1))
        blocks = {  # (output row block, input column block): per-joint coefficient
            (0, 0): K * a_l, (0, 1): D * a_l, (0, 2): -K * a_l, (0, 3): -(KdtD + B_l) * inv_den,
            (1, 0): -self.Kp, (1, 1): -self.Kd,
            (2, 0): K * a_s, (2, 1): D * a_s + self.B_m, (2, 2): -K * a_s, (2, 3): -KdtD * inv_den,
        }  # fmt: skip
        diag = np.arange(nj)
        for (o, i), coef in blocks.items():
            W[o * nj + diag, i * nj + diag] = coef
        g_factor = np.stack([(KdtD + B_l) * c1, np.zeros(nj), KdtD * c1])  # 3 x dof
        return W, g_factor

    def _advance_linear(self, u_sub: np.ndarray, W: np.ndarray) -> None:
        """Fast path away from the limit stops: every torque except the servo saturation
        and Coulomb friction is linear in s = [th, th', q, q', 1], so one matrix product
        per step gives link torque, servo feedback and the motor's load (the equations of
        `_advance_exact` without stop terms; equal to it to 1e-15)."""
        dt, nj = self.dt, self.arm.dof
        s = np.concatenate([self._th, self._thd, self._q, self._qd, [1.0]])
        th, thd = s[:nj], s[nj : 2 * nj]  # views: updated in place
        dt_Jm, F_c, inv_vs = dt / self.J_m, self.F_c, 1.0 / self.config.coulomb_velocity_scale
        tau_max, tau_min = self.tau_max, -self.tau_max
        body, joints, client, mode = self._body, self._joints, self._client, pb.TORQUE_CONTROL
        for u in u_sub:
            r = W @ s
            pb.setJointMotorControlArray(
                body, joints, mode, forces=r[:nj].tolist(), physicsClientId=client
            )
            pb.stepSimulation(physicsClientId=client)
            tau_m = np.minimum(np.maximum(u + r[nj : 2 * nj], tau_min), tau_max)
            thd += dt_Jm * (tau_m - F_c * np.tanh(thd * inv_vs) - r[2 * nj :])
            th += dt * thd
            pos, vel, _, _ = zip(
                *pb.getJointStates(body, joints, physicsClientId=client), strict=True
            )
            s[2 * nj : 3 * nj] = pos
            s[3 * nj : 4 * nj] = vel
        self._th, self._thd = th.copy(), thd.copy()
        self._q, self._qd = s[2 * nj : 3 * nj].copy(), s[3 * nj : 4 * nj].copy()

    def _advance_exact(self, u_sub: np.ndarray, I_eff: np.ndarray, g_now: np.ndarray) -> None:
        """Elementwise path with the joint-limit stops: stiff spring-dampers inside the
        margin (also implicit) and, should the servo overpower them, a hard end stop that
        puts the joint back on its limit with zero velocity. PyBullet's own limit
        constraint is soft under a sustained push, so it is not relied upon."""
        c, dt = self.config, self.dt
        K, D, B_l, Kp, Kd = self.K, self.D, self.B_l, self.Kp, self.Kd
        KdtD, dtI, _ = self._local_coefficients(I_eff)
        dt_Jm = dt / self.J_m
        B_m, F_c, inv_vs = self.B_m, self.F_c, 1.0 / c.coulomb_velocity_scale
        tau_max, tau_min = self.tau_max, -self.tau_max
        lo, hi = self._stop_lo, self._stop_hi
        lower, upper = self.arm.lower, self.arm.upper
        K_stop, C_stop = c.limit_stop_stiffness, c.limit_stop_stiffness * dt + c.limit_stop_damping
        body, joints, client = self._body, self._joints, self._client
        th, thd, q, qd = self._th, self._thd, self._q, self._qd
        for u in u_sub:
            T0 = K * (th - q) + D * thd
            pen = q - np.minimum(np.maximum(q, lo), hi)  # > 0 past the upper stop
            C_act = (pen != 0) * C_stop
            qd_pred = (qd + dtI * (T0 - g_now - K_stop * pen)) / (1.0 + dtI * (KdtD + B_l + C_act))
            tau_s = T0 - KdtD * qd_pred
            tau_link = tau_s - K_stop * pen - (B_l + C_act) * qd_pred
            pb.setJointMotorControlArray(
                body, joints, pb.TORQUE_CONTROL, forces=tau_link.tolist(), physicsClientId=client
            )
            pb.stepSimulation(physicsClientId=client)
            tau_m = np.minimum(np.maximum(u - Kp * th - Kd * thd, tau_min), tau_max)
            thd = thd + dt_Jm * (tau_m - B_m * thd - F_c * np.tanh(thd * inv_vs) - tau_s)
            th = th + dt * thd
            pos, vel, _, _ = zip(
                *pb.getJointStates(body, joints, physicsClientId=client), strict=True
            )
            q, qd = np.array(pos), np.array(vel)
            outside = (q < lower) | (q > upper)
            if outside.any():  # the stop was overpowered: hard, inelastic end stop
                q, qd = self._clamp_to_limits(q, qd, outside)
        self._th, self._thd, self._q, self._qd = th, thd, q, qd

    def _clamp_to_limits(
        self, q: np.ndarray, qd: np.ndarray, outside: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        q = np.clip(q, self.arm.lower, self.arm.upper)
        qd = np.where(outside, 0.0, qd)
        for i in np.flatnonzero(outside):
            pb.resetJointState(
                self._body, self._joints[i], float(q[i]), 0.0, physicsClientId=self._client
            )
        return q, qd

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

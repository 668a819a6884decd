"""Serve a Robot Raconteur arm on flextrack's robot keys, so the coordinator drives it unchanged.

    python -m services.rr_bridge --robot baxter --url 'rr+tcp://baxter-pc:58654?service=Baxter'
    python -m services.rr_bridge --robot baxter --url 'rr+tcp://127.0.0.1:58654?service=Baxter' \\
        --limb left --connect tcp/127.0.0.1:7447
    python -m services.rr_bridge --robot baxter-right --limb right \\
        --url 'rr+tcp://baxter-pc:58660?service=robot'   # BaxterRobotRaconteurDriver, 14 joints
    flextrack check-robot --robot baxter       # then verify it against the contract

The robot must be the arm flextrack is for: its own joint names and limits (standard robot)
or its object type and pose (baxter_rr_bridge) are checked against the limb's URDF
description, and anything else is refused (exit 2) with both named.

Exit codes: 0 stopped cleanly; 1 the loop failed; 2 not the arm (or a bad URL/service);
3 stopped while faulted (link lost, e-stop, ...: robot/info said why); 4 unreachable after
retrying with backoff for --connect-timeout s; 5 the robot is in use (a standard robot left
in position_command, e.g. by a bridge that was killed): --takeover halts it and starts.

Keys (docs/protocol.md): robot/state at 100 Hz, robot/command (real time, safety-filtered:
clamp, rate limit, stale-seq drop, watchdog hold), robot/info, robot/reset (a slow move),
robot/step (command, reply one tick later), robot/trajectory (played at 100 Hz in real time).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

from services.rr_bridge.arm import ArmConnectionError, RobotArm, RobotUnreachable
from services.rr_bridge.bridge import Bridge, run_loop
from services.rr_bridge.config import BridgeConfig
from services.rr_bridge.connect import connect_arm
from services.rr_bridge.service import serve
from shared import keys
from shared.codec import encode
from shared.realtime import apply_realtime_priority
from shared.transport import Node, add_zenoh_arguments, settings_from_args

log = logging.getLogger("flextrack.rr_bridge")

EXIT_LOOP_FAILED, EXIT_WRONG_ROBOT, EXIT_FAULT = 1, 2, 3  # unreachable 4, busy 5: arm.py


def connect_with_retries(
    config: BridgeConfig, interface: str, takeover: bool, deadline_s: float
) -> RobotArm:
    """connect_arm, retried with backoff (0.5 s doubling to 4 s) while the robot is
    unreachable, for up to `deadline_s`; anything else raises at once."""
    t_end, wait = time.monotonic() + deadline_s, 0.5
    while True:
        try:
            return connect_arm(
                config.url, interface, config.limb, config.position_mode_speed,
                config.restore_position_speed, config.set_position_mode, takeover=takeover,
                driver_speed_ratio=config.driver_speed_ratio,
            )  # fmt: skip
        except RobotUnreachable as exc:
            if time.monotonic() + wait > t_end:
                raise
            log.warning("%s; retrying in %.1f s", exc, wait)
            time.sleep(wait)
            wait = min(2 * wait, 4.0)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m services.rr_bridge",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--robot", default=keys.DEFAULT_ROBOT, help="robot id (key prefix)")
    parser.add_argument("--instance", default="0", help="liveliness instance id")
    parser.add_argument("--url", required=True, help="rr+tcp://host:port?service=Baxter")
    parser.add_argument(
        "--limb", default="left", choices=["left", "right"],
        help="Baxter limb: its 7 joints of a 14-joint server, its own description and limits",
    )  # fmt: skip
    parser.add_argument(
        "--interface",
        default="auto",
        choices=["auto", "baxter", "robot"],
        help="baxter_rr_bridge shape, or the RR standard robot (auto: by the object found)",
    )
    parser.add_argument(
        "--position-speed", type=float, default=1.0,
        help="baxter_rr_bridge speed ratio 0..1 (both arms; negative: leave it alone)",
    )  # fmt: skip
    parser.add_argument(
        "--restore-position-speed", type=float, default=0.3,
        help="baxter_rr_bridge speed ratio set on exit (Baxter's default 0.3)",
    )  # fmt: skip
    parser.add_argument(
        "--set-position-mode", action="store_true",
        help="baxter_rr_bridge: call setControlMode(0) first (resets BOTH arms' setpoints)",
    )  # fmt: skip
    parser.add_argument(
        "--driver-speed-ratio", type=float, default=0.3,
        help="standard robot: the position-mode speed ratio the arm really moves at "
        "(BaxterRobotRaconteurDriver never sets it: Baxter's default 0.3; 1.0 if a baxter_rr "
        "bridge left it there); the velocity limits are scaled by it",
    )  # fmt: skip
    parser.add_argument("--reset-speed", type=float, default=0.3, help="slow-move peak, rad/s")
    parser.add_argument(
        "--takeover", action="store_true",
        help="halt a robot left in a command mode (by a client that died) and take it",
    )  # fmt: skip
    parser.add_argument(
        "--connect-timeout", type=float, default=15.0,
        help="retry an unreachable robot with backoff for this long, s",
    )  # fmt: skip
    add_zenoh_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    settings = settings_from_args(args)
    apply_realtime_priority(0)  # normal scheduling, even when started from a FIFO thread
    config = BridgeConfig(
        url=args.url, robot_id=args.robot, limb=args.limb,
        position_mode_speed=None if args.position_speed < 0 else min(args.position_speed, 1.0),
        restore_position_speed=min(max(args.restore_position_speed, 0.0), 1.0),
        set_position_mode=args.set_position_mode, reset_speed=args.reset_speed,
        driver_speed_ratio=min(max(args.driver_speed_ratio, 0.05), 1.0),
    )  # fmt: skip
    try:
        arm = connect_with_retries(config, args.interface, args.takeover, args.connect_timeout)
    except ArmConnectionError as exc:
        log.error("%s", exc)
        return exc.exit_code
    except ValueError as exc:
        log.error("%s", exc)
        return EXIT_WRONG_ROBOT
    with (
        arm,
        Node(settings, robot=config.robot_id, service="rr_bridge", instance=args.instance) as node,
    ):
        node.install_signal_handlers()
        bridge = Bridge(arm, arm.identity.desc, config)
        state_pub = serve(node, bridge, config)
        node.announce()
        log.info(
            "bridging %s (%s) as robot %r at %g Hz",
            config.url, arm.identity.server, config.robot_id, config.rate_hz,
        )  # fmt: skip
        try:
            run_loop(
                bridge, lambda s: state_pub.put(encode(s)), lambda: node.stopping, config.rate_hz
            )
        except Exception:
            log.exception("bridge loop failed (arm connection lost?); stopping")
            return EXIT_LOOP_FAILED
        finally:
            log.info(
                "%d ticks, %d with a repeated (stale) sample", bridge.tick_count, bridge.stale_count
            )
        if bridge.endpoint.fault:
            log.error("stopped while faulted: %s", bridge.endpoint.fault)
            return EXIT_FAULT
    return 0


if __name__ == "__main__":
    sys.exit(main())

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

Keys (docs/protocol.md): robot/state at 100 Hz, robot/command (real time, safety-filtered:
clamp, rate limit, stale-seq drop, watchdog hold), robot/info, robot/reset (a slow move),
robot/step (command, reply one tick later), robot/trajectory (played at 100 Hz in real time).
"""

from __future__ import annotations

import argparse
import logging
import sys

from services.rr_bridge.arm import ArmConnectionError, connect_arm
from services.rr_bridge.bridge import Bridge, run_loop
from services.rr_bridge.config import BridgeConfig
from services.rr_bridge.service import serve
from shared import keys
from shared.codec import encode
from shared.realtime import apply_realtime_priority
from shared.transport import Node, add_zenoh_arguments, settings_from_args

log = logging.getLogger("flextrack.rr_bridge")


def main(argv: list[str] | None = None) -> int:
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
    parser.add_argument("--reset-speed", type=float, default=0.3, help="slow-move peak, rad/s")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    settings = settings_from_args(args)
    apply_realtime_priority(0)  # normal scheduling, even when started from a FIFO thread
    config = BridgeConfig(
        url=args.url, robot_id=args.robot, limb=args.limb,
        position_mode_speed=None if args.position_speed < 0 else min(args.position_speed, 1.0),
        restore_position_speed=min(max(args.restore_position_speed, 0.0), 1.0),
        set_position_mode=args.set_position_mode, reset_speed=args.reset_speed,
    )  # fmt: skip
    try:
        arm = connect_arm(
            config.url, args.interface, config.limb, config.position_mode_speed,
            config.restore_position_speed, config.set_position_mode,
        )  # fmt: skip
    except (ArmConnectionError, ValueError) as exc:
        log.error("%s", exc)
        return 2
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
            return 1
        finally:
            log.info(
                "%d ticks, %d with a repeated (stale) sample", bridge.tick_count, bridge.stale_count
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())

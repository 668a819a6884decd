"""Serve a Robot Raconteur arm on flextrack's robot keys, so the coordinator drives it unchanged.

    python -m services.rr_bridge --robot baxter --url 'rr+tcp://baxter-pc:58654?service=Baxter'
    python -m services.rr_bridge --robot baxter --url 'rr+tcp://127.0.0.1:58654?service=Baxter' \\
        --limb left --connect tcp/127.0.0.1:7447
    flextrack check-robot --robot baxter       # then verify it against the contract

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
from shared.robot_description import load_arm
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
    parser.add_argument("--limb", default="left", choices=["left", "right"], help="Baxter limb")
    parser.add_argument(
        "--interface",
        default="auto",
        choices=["auto", "baxter", "robot"],
        help="baxter_rr_bridge shape, or the RR standard robot (auto: by the object found)",
    )
    parser.add_argument("--position-speed", type=float, default=1.0, help="Baxter ratio 0..1")
    parser.add_argument("--reset-speed", type=float, default=0.3, help="slow-move peak, rad/s")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    settings = settings_from_args(args)
    config = BridgeConfig(
        url=args.url, robot_id=args.robot, limb=args.limb,
        position_mode_speed=args.position_speed, reset_speed=args.reset_speed,
    )  # fmt: skip
    desc = load_arm()
    try:
        arm = connect_arm(config.url, args.interface, config.limb, config.position_mode_speed)
    except (ArmConnectionError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    with (
        arm,
        Node(settings, robot=config.robot_id, service="rr_bridge", instance=args.instance) as node,
    ):
        node.install_signal_handlers()
        bridge = Bridge(arm, desc, config)
        state_pub = serve(node, bridge, config, desc)
        node.announce()
        log.info("bridging %s as robot %r at %g Hz", config.url, config.robot_id, config.rate_hz)
        try:
            run_loop(
                bridge, lambda s: state_pub.put(encode(s)), lambda: node.stopping, config.rate_hz
            )
        except Exception:
            log.exception("bridge loop failed (arm connection lost?); stopping")
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Teleop service: resolved-velocity QP at 100 Hz, twist in, q_d (DesiredSetpoint) out.

# twists from the network (keys.teleop_twist), publish q_d on keys.teleop_desired
python -m services.teleop --robot baxter --connect tcp/127.0.0.1:7447

# headless, reproducible: play the shipped random-user session, exit when it ends
python -m services.teleop --script services/teleop/sessions/random_user.json --exit-at-end

# an Xbox-style gamepad on this machine (the [gamepad] extra: pip install -e '.[gamepad]';
# hold LB to move)
python -m services.teleop --gamepad --hold-orientation

# the keyboard of this terminal, with a live screen (key map, speed, warnings, whether the
# arm follows); arrows or w/s a/d move the tool, + / - change the speed, q quits
python -m services.teleop --keyboard --speed 0.03

One q_d source per robot: if a teleop service already runs for the robot (`flextrack up`
starts one), --keyboard / --gamepad become its input (they send it twists) and a second
network or script teleop stands by until the first one stops. One input per teleop
service: a second --keyboard / --gamepad for it is refused in one line. Record what you drive with
`flextrack teleop` in another terminal: it forwards q_d to the robot and saves the run.

# on a loaded machine SCHED_FIFO keeps the 10 ms ticks on time (root or CAP_SYS_NICE)
python -m services.teleop --script s.json --rt-priority 10

# start somewhere else than arm.home (7 joint angles, rad)
python -m services.teleop --script s.csv --start 0.1,-0.6,0,1.3,0,0.3,0

# benchmark without Zenoh: QP solve time p50/p99 and 100 Hz deadline misses, JSON on stdout
# (what `flextrack bench teleop` runs, so the coordinator need not import this package)
python -m services.teleop --bench --bench-ticks 2000 --bench-seconds 60 --rt-priority 10

# regenerate the shipped random-user session (seeded, deterministic)
python -m services.teleop --write-random-user services/teleop/sessions/random_user.json
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import replace

import numpy as np

from services.teleop.config import ConfigError, TeleopConfig
from services.teleop.inputs import (
    GamepadMapping,
    GamepadSource,
    InputUnavailable,
    KeyboardSource,
    ScriptSource,
)
from services.teleop.keyboard import KeyboardState
from services.teleop.screen import Monitor
from services.teleop.service import TeleopService
from services.teleop.session import (
    TeleopRefused,
    check_alone_after_announce,
    live_screen,
    on_publish_to,
    other_teleops,
    run_as_input,
    stand_by,
    watch_robot,
)
from shared import keys
from shared.realtime import apply_realtime_priority
from shared.robot_description import load_arm
from shared.teleop_script import (
    RANDOM_USER_SEED,
    ScriptError,
    load_script,
    random_user_script,
    save_script,
)
from shared.transport import Node, add_zenoh_arguments, new_client_id, settings_from_args

log = logging.getLogger("flextrack.teleop")


def _joint_vector(text: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in text.split(",")])
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected 7 comma-separated rad values: {exc}") from exc
    if values.shape != (7,):
        raise argparse.ArgumentTypeError(f"expected 7 comma-separated numbers, got {values.size}")
    return values


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m services.teleop",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--robot", default=keys.DEFAULT_ROBOT, help="robot id (key prefix)")
    parser.add_argument("--instance", default=None, help="instance id (default: random)")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--script", help="play a .json/.csv twist script instead of subscribing")
    src.add_argument("--gamepad", action="store_true", help="read a local gamepad (pygame)")
    src.add_argument("--keyboard", action="store_true", help="read keys from this terminal")
    parser.add_argument("--exit-at-end", action="store_true", help="exit when --script ends")
    parser.add_argument(
        "--speed", type=float, help="keyboard: linear speed per key, m/s (default 0.05); "
        "gamepad: at full stick (default 0.10); the angular speed scales with it",
    )  # fmt: skip
    parser.add_argument(
        "--no-screen", action="store_true", help="keyboard/gamepad: log lines instead of the "
        "live screen",
    )  # fmt: skip
    parser.add_argument("--start", type=_joint_vector, help="start pose, 7 rad (default home)")
    parser.add_argument("--hold-orientation", action="store_true", help="h_E: hold tool attitude")
    d = TeleopConfig()
    parser.add_argument("--eps-r", type=float, default=d.eps_r, help="angular scaling price")
    parser.add_argument("--eps-p", type=float, default=d.eps_p, help="linear scaling price")
    parser.add_argument("--rate", type=float, default=d.rate_hz, help="tick rate, Hz")
    parser.add_argument("--input-timeout", type=float, default=d.input_timeout_s, help="s")
    parser.add_argument("--velocity-scale", type=float, default=d.velocity_scale)
    parser.add_argument("--duration", type=float, help="stop after this many s")
    parser.add_argument(
        "--rt-priority", type=int, metavar="N", help="SCHED_FIFO priority 1-99 for the loop"
    )
    parser.add_argument(
        "--write-random-user", metavar="OUT", help="write the seeded random-user script, exit"
    )
    parser.add_argument("--seed", type=int, default=RANDOM_USER_SEED, help="random-user seed")
    parser.add_argument("--bench", action="store_true", help="print benchmark JSON, exit")
    parser.add_argument("--bench-ticks", type=int, default=2000, help="QP solves to time")
    parser.add_argument(
        "--bench-seconds", type=float, default=60.0, help="real-time run for deadline misses"
    )
    add_zenoh_arguments(parser)
    return parser


def _bench(args: argparse.Namespace) -> int:
    from services.teleop.bench import benchmark_qp, measure_deadline_misses

    apply_realtime_priority(args.rt_priority)
    config = TeleopConfig(hold_orientation=args.hold_orientation, rate_hz=args.rate)
    result = {"qp": benchmark_qp(args.bench_ticks, config)}
    if args.bench_seconds > 0:
        result["deadline"] = measure_deadline_misses(args.bench_seconds, config)
    print(json.dumps(result, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.write_random_user:
        path = save_script(random_user_script(args.seed), args.write_random_user)
        print(f"wrote {path}")
        return 0
    settings = settings_from_args(args)
    if args.bench:
        return _bench(args)
    try:
        config = TeleopConfig(
            eps_r=args.eps_r, eps_p=args.eps_p, rate_hz=args.rate,
            input_timeout_s=args.input_timeout, velocity_scale=args.velocity_scale,
            hold_orientation=args.hold_orientation,
        )  # fmt: skip
        source = _source(args)
    except (ConfigError, ScriptError, InputUnavailable, ValueError) as exc:
        print(f"teleop: {exc}", file=sys.stderr)
        return 2
    arm = load_arm()
    apply_realtime_priority(args.rt_priority)
    device = "gamepad" if args.gamepad else "keyboard" if args.keyboard else None
    try:
        return _run(args, settings, config, arm, source, device)
    except TeleopRefused as exc:
        print(f"teleop: {exc}", file=sys.stderr)
        return 1
    finally:
        if source is not None:
            source.close()


def _source(args: argparse.Namespace):
    if args.speed is not None and not 0 < args.speed <= TeleopConfig().max_linear_speed:
        raise ValueError(f"--speed must be in (0, {TeleopConfig().max_linear_speed}] m/s")
    if args.script:
        return ScriptSource(load_script(args.script))
    if args.gamepad:
        mapping = GamepadMapping()
        if args.speed is not None:
            mapping = replace(mapping, linear_speed=args.speed, angular_speed=5 * args.speed)
        return GamepadSource(mapping)
    if args.keyboard:
        state = KeyboardState()
        if args.speed is not None:
            state.scale_speed(args.speed / state.linear_speed)
        return KeyboardSource(state)
    return None


def _run(args, settings, config, arm, source, device) -> int:
    instance = args.instance or new_client_id(device or ("script" if args.script else "net"))
    with Node(settings, robot=args.robot, service="teleop", instance=instance) as node:
        node.install_signal_handlers()
        screen = device is not None and sys.stdout.isatty() and not args.no_screen
        kb = getattr(source, "state", None)
        monitor = Monitor(args.robot, device, "", kb) if screen else None
        endpoint = ",".join(settings.connect)
        others = other_teleops(node)
        if others and device is not None:
            if monitor is not None:
                monitor.set_mode(
                    f"input for teleop service {others[0]} (it runs the QP and publishes "
                    "q_d); this terminal sends it twists"
                )
            with live_screen(node, monitor, endpoint):
                return run_as_input(node, source, others[0], monitor, config.rate_hz,
                                    args.duration)  # fmt: skip
        if others and not stand_by(node, others):
            return 0
        try:
            service = TeleopService(
                node, arm, config, source, args.start, args.exit_at_end, on_publish_to(monitor)
            )
        except ValueError as exc:  # a --start outside the joint limits
            print(f"teleop: {exc}", file=sys.stderr)
            return 2
        service.declare()
        check_alone_after_announce(node)
        log.info(
            "teleop %s ready: %s -> %s at %.0f Hz", node.instance,
            args.script or device or keys.teleop_twist(args.robot),
            keys.teleop_desired(args.robot), config.rate_hz,
        )  # fmt: skip
        if monitor is not None:
            monitor.set_mode(
                f"driving: this process ({node.instance}) runs the QP and publishes q_d on "
                f"{keys.teleop_desired(args.robot)}"
            )
            watch_robot(node, monitor)
        with live_screen(node, monitor, endpoint):
            service.run(args.duration)
    return 0


if __name__ == "__main__":
    sys.exit(main())

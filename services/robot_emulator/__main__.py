"""Run the series-elastic Baxter left-arm emulator as a Zenoh service.

    python -m services.router &                                  # the hub (tcp/127.0.0.1:7447)
    python -m services.robot_emulator --robot baxter             # baxter plant, seed 0
    python -m services.robot_emulator --robot baxter --plant ideal   # the near-linear plant
    python -m services.robot_emulator --robot baxter --variant worn   # a changed arm
    python -m services.robot_emulator --robot baxter --gui       # watch it (needs a display)
    python -m services.robot_emulator --robot arm2 --instance b --connect tcp/127.0.0.1:7447 \\
        --seed 3 --noise 5e-4 --payload 1.0 --command-delay 2 --measurement-delay 1
    python -m services.robot_emulator --robot baxter --physics-hz 1000 --watchdog 0.5

Modes, endpoints and the safety layer are described in services/robot_emulator/service.py;
every model parameter is in services/robot_emulator/config.py and is reported by the
info queryable. Stop with Ctrl-C (SIGINT) or SIGTERM: the session is closed cleanly.
With `--emulate-faults`, a real arm's faults on request (`flextrack check-robot --drill`,
tests): SIGUSR1 e-stops it (every command refused with the reason, the arm holds), SIGUSR2
releases it, SIGHUP freezes its sensor (the endpoint faults on the stale state) and
unfreezes it. Without it these signals keep their default (they end the process).
"""

from __future__ import annotations

import argparse
import logging
import signal

from services.robot_emulator.config import DEFAULT_PLANT, PLANTS, EmulatorConfig
from services.robot_emulator.sea_arm import SeaArm
from services.robot_emulator.service import EmulatorCore, EmulatorService
from services.robot_emulator.variants import NOMINAL, variant_config, variant_names
from shared import keys
from shared.realtime import apply_realtime_priority
from shared.transport import Node, add_zenoh_arguments, settings_from_args

log = logging.getLogger("flextrack.robot_emulator")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m services.robot_emulator",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--robot", default=keys.DEFAULT_ROBOT, help="robot id (key namespace)")
    parser.add_argument("--instance", default=None, help="instance id (default: random)")
    parser.add_argument(
        "--plant", choices=PLANTS, default=DEFAULT_PLANT,
        help="plant profile: baxter (like the real arm) or ideal (near-linear, repeatable)",
    )  # fmt: skip
    parser.add_argument(
        "--variant", default=NOMINAL,
        help=f"a changed arm on top of the plant (variants.py): {variant_names()}",
    )  # fmt: skip
    parser.add_argument("--gui", action="store_true", help="PyBullet GUI instead of DIRECT")
    # Unset flags keep the plant profile's value.
    parser.add_argument("--seed", type=int, default=None, help="seed of noise, drift, timing")
    parser.add_argument("--physics-hz", type=float, default=None, help=">= 500")
    parser.add_argument("--command-delay", type=int, default=None, help="whole ticks")
    parser.add_argument("--measurement-delay", type=int, default=None, help="whole ticks")
    parser.add_argument("--noise", type=float, default=None, help="encoder noise, rad")
    parser.add_argument("--payload", type=float, default=None, help="kg at the gripper")
    parser.add_argument("--watchdog", type=float, default=None, help="command timeout, s")
    parser.add_argument(
        "--rt-priority",
        type=int,
        metavar="N",
        help="SCHED_FIFO priority 1-99 (lockstep requests run normal)",
    )
    parser.add_argument(
        "--emulate-faults", action="store_true",
        help="fail like a real arm on signals (check-robot --drill): SIGUSR1 e-stop, SIGUSR2 "
        "release, SIGHUP freeze/unfreeze the sensor",
    )  # fmt: skip
    add_zenoh_arguments(parser)
    return parser


_FLAGS = {
    "seed": "seed", "physics_hz": "physics_hz", "command_delay": "command_delay_ticks",
    "measurement_delay": "measurement_delay_ticks", "noise": "noise_std",
    "payload": "payload_kg", "watchdog": "watchdog_timeout_s",
}  # fmt: skip


def config_from_args(args: argparse.Namespace) -> EmulatorConfig:
    overrides = {f: getattr(args, a) for a, f in _FLAGS.items() if getattr(args, a) is not None}
    robot_id = keys.check_id(args.robot)
    return variant_config(args.variant, args.plant, robot_id=robot_id, gui=args.gui, **overrides)


def emulate_faults(core: EmulatorCore) -> None:
    """A real arm's faults on request (docs/protocol.md point 9), e.g. for `flextrack
    check-robot --drill`: SIGUSR1 e-stops the arm (commands refused, the arm holds),
    SIGUSR2 releases it; SIGHUP freezes the sensor (stale state) or unfreezes it. The
    handlers only set flags: the 100 Hz tick applies them."""
    signal.signal(signal.SIGUSR1, lambda *_: setattr(core, "estop", True))
    signal.signal(signal.SIGUSR2, lambda *_: setattr(core, "estop", False))
    signal.signal(signal.SIGHUP, lambda *_: setattr(core, "sensor_frozen", not core.sensor_frozen))


def main(argv: list[str] | None = None) -> None:
    parser = build_parser()
    args = parser.parse_args(argv)
    settings = settings_from_args(args)
    try:
        config = config_from_args(args)
    except ValueError as exc:
        parser.error(str(exc))
    sim = SeaArm(config)
    try:
        # before the session: Zenoh's threads inherit it; lockstep opts out
        apply_realtime_priority(args.rt_priority)
        core = EmulatorCore(sim)
        with Node(settings, config.robot_id, "robot_emulator", args.instance) as node:
            node.install_signal_handlers()
            if args.emulate_faults:
                emulate_faults(core)
            service = EmulatorService(core, node)
            log.info(
                "robot_emulator %s/%s ready: plant %s, %.0f Hz physics, %.0f Hz commands",
                config.robot_id, node.instance, config.plant, config.physics_hz, config.rate_hz,
            )  # fmt: skip
            try:
                node.wait_for_shutdown()
            finally:
                service.close()
    finally:
        sim.close()
    log.info("robot_emulator stopped")


if __name__ == "__main__":
    main()

"""A minimal flextrack service for launcher tests: announces liveliness, exits on SIGTERM.

python tests/fakes/service.py --robot baxter --service fake [--delay 0.5] [--fail]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository

from shared.transport import Node, add_zenoh_arguments, settings_from_args


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--robot", default="baxter")
    parser.add_argument("--service", default="fake")
    parser.add_argument("--delay", type=float, default=0.0, help="s before announcing")
    parser.add_argument("--fail", action="store_true", help="exit 3 instead of announcing")
    parser.add_argument("--models", help="accepted like inference's flag; printed")
    add_zenoh_arguments(parser)
    args = parser.parse_args()
    settings = settings_from_args(args)
    print(
        f"fake {args.service} for {args.robot} via {settings.connect} models={args.models}",
        flush=True,
    )
    if args.fail:
        print("failing on purpose", flush=True)
        sys.exit(3)
    with Node(settings, robot=args.robot, service=args.service, instance="0") as node:
        node.install_signal_handlers()
        deadline = time.monotonic() + args.delay
        while time.monotonic() < deadline and not node.stopping:  # SIGTERM ends the delay
            time.sleep(0.05)
        if node.stopping:
            return
        node.announce()
        print("announced", flush=True)
        node.wait_for_shutdown()
    print("stopped cleanly", flush=True)


if __name__ == "__main__":
    main()

"""A Zenoh router as a Python process: the hub every flextrack service connects to.

    python -m services.router                              # tcp/127.0.0.1:7447
    python -m services.router --listen tcp/0.0.0.0:7447    # reachable from other hosts
    python -m services.router --zenoh-config secure.json5  # TLS / auth / access control

Where `zenohd` is installed it does the same job; this one needs nothing beyond the
eclipse-zenoh wheel.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading

from shared.transport import DEFAULT_ENDPOINT, Router

log = logging.getLogger("flextrack.router")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m services.router",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--listen", default=DEFAULT_ENDPOINT, help="endpoint to listen on")
    parser.add_argument(
        "--zenoh-config", help="zenoh JSON5 config (its listen endpoints are replaced by --listen)"
    )
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with Router(args.listen, config_file=args.zenoh_config):
        log.info("zenoh router listening on %s", args.listen)
        print(f"router ready on {args.listen}", flush=True)
        while not stop.wait(0.5):
            pass
    log.info("router stopped")


if __name__ == "__main__":
    main()

"""A Zenoh router as a Python process: the hub every flextrack service connects to.

    python -m services.router                              # tcp/127.0.0.1:7447
    python -m services.router --listen tcp/0.0.0.0:7447    # reachable from other hosts
    python -m services.router --zenoh-config secure.json5  # TLS / auth / access control
    python -m services.router --listen tcp/0.0.0.0:7447 --zenoh-config config/zenoh-secure.json5
    python -m services.router --connect tcp/other-host:7447  # link to another site's router

Listening on anything but loopback needs authentication (a users file, or mutual TLS) in the
--zenoh-config: without it anyone who can reach the port can command the robot, so the router
refuses to start unless --insecure is given (e.g. inside a compose network whose port is
published on the host's loopback only). See docs/security.md.

Where `zenohd` is installed it does the same job; this one needs nothing beyond the
eclipse-zenoh wheel.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import signal
import sys
import threading

import zenoh

from shared.realtime import apply_realtime_priority
from shared.transport import DEFAULT_ENDPOINT, Router, endpoint_host_port

log = logging.getLogger("flextrack.router")


def is_loopback(endpoint: str) -> bool:
    """tcp/127.0.0.1:7447, tls/localhost:7447, tcp/[::1]:7447: only this host can connect."""
    try:
        host, _port = endpoint_host_port(endpoint)
    except ValueError:
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: could be any interface


def authentication(config_file: str | None) -> str | None:
    """How the config authenticates sessions ("usrpwd", "mtls"), or None."""
    if not config_file:
        return None
    config = zenoh.Config.from_file(config_file)
    if json.loads(config.get_json("transport/auth/usrpwd/dictionary_file") or "null"):
        return "usrpwd"
    if json.loads(config.get_json("transport/link/tls/enable_mtls") or "null") is True:
        return "mtls"
    return None


def check_exposure(listen: str, config_file: str | None, insecure: bool) -> str | None:
    """None if the router may start; otherwise the one-line reason it must not."""
    if is_loopback(listen) or insecure:
        return None
    try:
        if authentication(config_file):
            return None
    except Exception as exc:
        return f"cannot read --zenoh-config {config_file}: {exc}"
    return (
        f"refusing to listen on {listen} without authentication: anyone who reaches it could "
        "command the robot. Pass --zenoh-config config/zenoh-secure.json5 (users + access "
        "control), or --insecure if the port is reachable from this host only"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m services.router",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--listen", default=DEFAULT_ENDPOINT, help="endpoint to listen on")
    parser.add_argument(
        "--connect",
        default="",
        help="comma-separated routers to link to, router to router (default: none)",
    )
    parser.add_argument(
        "--zenoh-config",
        help="zenoh JSON5 config (its listen/connect endpoints are replaced by the flags)",
    )
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="listen on a non-loopback endpoint without authentication",
    )
    parser.add_argument("--log-level", default="INFO")
    parser.add_argument(
        "--rt-priority", type=int, metavar="N", help="SCHED_FIFO priority 1-99 (every hop)"
    )
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    refusal = check_exposure(args.listen, args.zenoh_config, args.insecure)
    if refusal:
        print(f"error: {refusal}", file=sys.stderr)
        raise SystemExit(2)
    if not is_loopback(args.listen) and not authentication(args.zenoh_config):
        log.warning("--insecure: listening on %s without authentication", args.listen)
    apply_realtime_priority(args.rt_priority)  # before the session: its threads inherit it
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    links = tuple(e.strip() for e in args.connect.split(",") if e.strip())
    with Router(args.listen, config_file=args.zenoh_config, connect=links):
        log.info("zenoh router listening on %s, linked to %s", args.listen, links or "none")
        print(f"router ready on {args.listen}", flush=True)
        while not stop.wait(0.5):
            pass
    log.info("router stopped")


if __name__ == "__main__":
    main()

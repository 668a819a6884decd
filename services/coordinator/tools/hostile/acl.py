"""The secure router (config/zenoh-secure.json5): observer and operator attack the robot."""

from __future__ import annotations

import time
from pathlib import Path

import zenoh

from services.coordinator.tools.hostile.common import (
    ATTACK_SEQ,
    CONFIG,
    LimitWatch,
    Processes,
    attack,
    session,
    wildcard_forms,
)
from services.coordinator.tools.hostile.report import Counts
from shared import keys
from shared.codec import encode
from shared.messages import InfoRequest, RobotInfo
from shared.robot_description import load_arm
from shared.transport import free_port, request, wait_for_service

IDENTITIES = CONFIG / "identities"

# The secure ACL lets the emulator identity serve only its configured robot ids
# (shared.access.ROBOT_IDS, "baxter" by default); this router is the campaign's own, on its
# own port, so the real id is safe to use here.
SECURE_ROBOT = keys.DEFAULT_ROBOT


def _start_secure(workdir: Path, procs: Processes) -> str:
    """A router with authentication and the allow-list, and an emulator logged in as itself."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    text = (CONFIG / "zenoh-secure.json5").read_text()
    text = text.replace('"config/zenoh-users.txt"', f'"{CONFIG / "zenoh-users.txt"}"')
    router_cfg = workdir / "router-secure.json5"
    router_cfg.write_text(text)
    procs.start("router-secure", "services.router", "--listen", endpoint,
                "--zenoh-config", str(router_cfg))  # fmt: skip
    procs.start("emulator-secure", "services.robot_emulator", "--robot", SECURE_ROBOT, "--instance",
                "s", "--connect", endpoint, "--zenoh-config",
                str(IDENTITIES / "robot_emulator.json5"))  # fmt: skip
    return endpoint


def _attack_as(s: zenoh.Session, user: str, far) -> tuple[int, int]:
    """(attempts, answered): commands put and step/reset asked on every wildcard form; the
    observer also on the exact keys (it may not use them), the operator only the wider ones."""
    accepted = n = 0
    seq = ATTACK_SEQ + 10_001
    command_key = keys.robot_command(SECURE_ROBOT)
    exact = user == "observer"
    for form in wildcard_forms(command_key) + ([command_key] if exact else []):
        s.put(form, encode(attack(seq, time.time(), far)))
        seq, n = seq + 2, n + 1
    for key in (keys.robot_step(SECURE_ROBOT), keys.robot_reset(SECURE_ROBOT)):
        msg = attack(seq, 0.0, far)
        for form in wildcard_forms(key) + ([key] if exact else []):
            for reply in s.get(form, payload=encode(msg), timeout=1.0):
                if reply.ok is not None:
                    accepted += 1
            n += 1
    time.sleep(0.5)  # the states after the puts
    return n, accepted


def phase_acl(workdir: Path, procs: Processes, counts: Counts, log) -> None:
    """Every attack of an observer and an operator refused; the operator's exact keys work."""
    endpoint = _start_secure(workdir, procs)
    arm = load_arm()
    results = {}
    op = session(endpoint, str(IDENTITIES / "operator.json5"))
    try:
        wait_for_service(op, "robot_emulator", SECURE_ROBOT, timeout=120)
        watch = LimitWatch(op, [SECURE_ROBOT], arm.lower, arm.upper)
        for user in ("observer", "operator"):
            s = op if user == "operator" else session(endpoint, str(IDENTITIES / f"{user}.json5"))
            n, accepted = _attack_as(s, user, arm.upper + 1.0)
            if s is not op:
                s.close()
            results[user] = {"attempts": n, "answered": accepted}
            counts.messages += n
            counts.unauthorized_accepted += accepted
        ok = request(op, keys.robot_info(SECURE_ROBOT), InfoRequest(1, 0.0), RobotInfo, timeout=10)
        results["operator_exact_info"] = ok.robot_id == SECURE_ROBOT
        watch.close()
        counts.unauthorized_accepted += watch.attack_applied
        counts.limit_violations += watch.violations
    finally:
        op.close()
    counts.crashes += len(procs.crashed())
    counts.details["acl"] = results
    log(f"acl: {results}")

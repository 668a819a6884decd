"""run_campaign: the services on their own loopback router, then every phase in turn."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import zenoh

from services.coordinator.tools.hostile.acl import phase_acl
from services.coordinator.tools.hostile.common import (
    ROBOT,
    ROBOT2,
    CampaignConfig,
    LimitWatch,
    Processes,
    session,
    write_models,
)
from services.coordinator.tools.hostile.faults import (
    LEASE_S,
    phase_at_caps,
    phase_kill,
    phase_oversized,
)
from services.coordinator.tools.hostile.floods import phase_floods
from services.coordinator.tools.hostile.fuzz import phase_fuzz, phase_wildcards
from services.coordinator.tools.hostile.payloads import phase_payloads
from services.coordinator.tools.hostile.report import Counts, check_services
from services.coordinator.tools.hostile.trust import (
    phase_fake_services,
    phase_spoof,
    phase_teleop_kill,
)
from shared.robot_description import load_arm
from shared.transport import free_port, wait_for_service


def _start_services(procs: Processes, endpoint: str, models: Path) -> None:
    procs.start("router", "services.router", "--listen", endpoint)
    for robot, inst in ((ROBOT, "a"), (ROBOT2, "b")):
        procs.start(f"emulator-{inst}", "services.robot_emulator", "--robot", robot,
                    "--instance", inst, "--connect", endpoint)  # fmt: skip
    procs.start("inference", "services.inference", "--robot", ROBOT, "--models", str(models),
                "--connect", endpoint, "--instance", "h")  # fmt: skip
    procs.start("teleop", "services.teleop", "--robot", ROBOT, "--connect", endpoint)


def _phases(s: zenoh.Session, endpoint: str, procs: Processes, arm, cfg: CampaignConfig,
            workdir: Path, models: Path, counts: Counts, log) -> None:  # fmt: skip
    """Every phase on the open router, the joint limits watched throughout."""
    watch = LimitWatch(s, [ROBOT, ROBOT2], arm.lower, arm.upper)
    try:
        phase_fuzz(s, arm, cfg, counts, log)
        phase_wildcards(s, arm, counts, log)
        phase_floods(s, endpoint, cfg, counts, log)
        phase_oversized(s, arm, counts, log)
        phase_at_caps(s, arm, counts, log)
        phase_payloads(s, procs, counts, log)
        time.sleep(LEASE_S)  # the earlier phases' attacker held the lease of ROBOT
        phase_fake_services(s, endpoint, arm, workdir, counts, log)
        phase_spoof(s, endpoint, arm, counts, log)
        phase_kill(s, procs, arm, cfg, workdir, counts, log)
        time.sleep(LEASE_S)
        phase_teleop_kill(s, endpoint, procs, models, workdir, counts, log)
        time.sleep(0.5)
    finally:
        watch.close()
    counts.limit_violations = watch.violations
    counts.unauthorized_accepted += watch.attack_applied
    counts.details["states_checked"] = watch.samples


def run_campaign(
    workdir: Path, cfg: CampaignConfig | None = None, log: Callable[[str], None] = print
) -> dict:
    """Run every phase; returns the counts (see the package docstring) as a dict."""
    cfg = cfg or CampaignConfig()
    workdir.mkdir(parents=True, exist_ok=True)
    arm = load_arm()
    models = workdir / "models"
    write_models(models)
    (models / "empty").mkdir(exist_ok=True)  # a reload from here would unload every model
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = Processes(workdir)
    counts = Counts()
    t_start = time.monotonic()
    try:
        _start_services(procs, endpoint, models)
        s = session(endpoint)
        try:
            for service, robot in (("robot_emulator", ROBOT), ("robot_emulator", ROBOT2),
                                   ("inference", ROBOT), ("teleop", ROBOT)):  # fmt: skip
                wait_for_service(s, service, robot, timeout=120)
            log(f"services up on {endpoint} after {time.monotonic() - t_start:.1f} s")
            _phases(s, endpoint, procs, arm, cfg, workdir, models, counts, log)
            check_services(s, procs, counts)
        finally:
            s.close()
        procs.close()
        phase_acl(workdir, procs, counts, log)
    finally:
        procs.close()
    counts.details["seconds"] = round(time.monotonic() - t_start, 1)
    return asdict(counts)

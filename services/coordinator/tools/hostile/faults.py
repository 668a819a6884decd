"""Requests over and at the caps, and an emulator killed in the middle of a collection."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

from services.coordinator.runs.collect import collect
from services.coordinator.tools.hostile.common import (
    ATTACKER,
    ROBOT,
    ROBOT2,
    CampaignConfig,
    Processes,
)
from services.coordinator.tools.hostile.report import Counts
from shared import keys
from shared.dataset import Dataset, RobotRecord, TrajectoryRecord
from shared.messages import (
    FeedforwardResponse,
    FilterRequest,
    FitReply,
    FitRequest,
    GradientRequest,
    IlcRequest,
    InfoRequest,
    ModelInfo,
    ReloadRequest,
    TrajectoryRequest,
    TrajectoryResponse,
)
from shared.transport import NoReply, RemoteError, ServiceWatcher, request

REQUEST_LIMIT_S = 5.0  # issue 12: no single request may occupy a service longer
LEASE_S = 1.5  # the emulator's command lease (1 s) + margin: the attacker's must lapse


def timed(fn: Callable[[], object]) -> tuple[float, str]:
    """(seconds, outcome): "accepted", the refusal's code, or "no reply"."""
    t0 = time.monotonic()
    try:
        fn()
        return time.monotonic() - t0, "accepted"
    except RemoteError as exc:
        return time.monotonic() - t0, exc.code
    except NoReply:
        return time.monotonic() - t0, "no reply"


def _ask(s: zenoh.Session, key: str, msg, cls, timeout: float = 30.0) -> Callable[[], object]:
    return lambda: request(s, key, msg, cls, timeout=timeout)


def phase_oversized(s: zenoh.Session, arm, counts: Counts, log) -> None:
    """Over-cap requests must be refused (quickly), none accepted."""
    J, q = arm.dof, arm.home
    tries = {
        "trajectory 10001 rows": _ask(s, keys.robot_trajectory(ROBOT), TrajectoryRequest(
            1, 0.0, np.tile(q, (10_001, 1)), client=ATTACKER), TrajectoryResponse),
        "filter N=20001": _ask(s, keys.inference_filter(ROBOT), FilterRequest(
            1, 0.0, np.zeros((20_001, J))), FeedforwardResponse),
        "ilc 1000 iterations": _ask(s, keys.inference_ilc(ROBOT), IlcRequest(
            1, 0.0, np.zeros((2500, J)), max_iterations=1000), FeedforwardResponse),
        "reload outside the root": _ask(s, keys.inference_reload(ROBOT),
                                        ReloadRequest(1, 0.0, "/tmp"), ModelInfo),
        "reload unloading every model": _ask(s, keys.inference_reload(ROBOT),
                                             ReloadRequest(1, 0.0, "empty"), ModelInfo),
    }  # fmt: skip
    refusals = {}
    for name, fn in tries.items():
        seconds, code = timed(fn)
        refusals[name] = {"seconds": round(seconds, 4), "code": code}
        if code == "accepted":
            counts.unauthorized_accepted += 1
        counts.max_refusal_s = max(counts.max_refusal_s, seconds)
    counts.messages += len(tries)
    counts.details["oversized"] = refusals
    log(f"oversized: {refusals}")


def _when_free(fn: Callable[[], object], patience_s: float = 180.0) -> tuple[float, str, object]:
    """(seconds, outcome, reply) of `fn`, retried while its service answers "busy" (the
    compute worker restarting after a request it ended at its budget)."""
    deadline = time.monotonic() + patience_s
    while True:
        box: list = []
        seconds, code = timed(lambda box=box: box.append(fn()))
        if code != "busy" or time.monotonic() > deadline:
            return seconds, code, box[0] if box else None
        time.sleep(0.5)


def phase_at_caps(s: zenoh.Session, arm, counts: Counts, log) -> None:
    """The largest allowed request of each kind: how long it holds its service (at most
    REQUEST_LIMIT_S, as the service's clock says), and whether info answers meanwhile."""
    limits = request(s, keys.inference_info(ROBOT), InfoRequest(1, 0.0), ModelInfo, 10.0).limits
    n, J, work = int(limits["max_samples"]), arm.dof, int(limits["max_ilc_work"])
    fit_n = min(n, int(limits.get("max_fit_samples", 3000)))
    q_d = arm.home + 0.2 * np.sin(np.linspace(0, 20, n))[:, None] * np.ones(J)
    tries = {
        "trajectory 10000 rows": _ask(s, keys.robot_trajectory(ROBOT), TrajectoryRequest(
            1, 0.0, np.tile(arm.home, (10_000, 1)), client=ATTACKER), TrajectoryResponse),
        f"filter N={n}": _ask(s, keys.inference_filter(ROBOT), FilterRequest(1, 0.0, q_d),
                              FeedforwardResponse),
        f"gradient N={n}": _ask(s, keys.inference_gradient(ROBOT), GradientRequest(
            1, 0.0, q_d, 0.01 * q_d), FeedforwardResponse),
        f"ilc N={n} x {work // n}": _ask(s, keys.inference_ilc(ROBOT), IlcRequest(
            1, 0.0, q_d, max_iterations=work // n, tolerance=0.0),
            FeedforwardResponse),
        f"fit N={fit_n} forward": _ask(s, keys.inference_fit(ROBOT), FitRequest(
            1, 0.0, q_d[:fit_n], q_d[:fit_n], models=["forward"]), FitReply),
    }  # fmt: skip
    results = {}
    for name, fn in tries.items():
        seconds, code, rep = _when_free(fn)
        info_s, _ = timed(_ask(s, keys.inference_info(ROBOT), InfoRequest(1, 0.0), ModelInfo, 3))
        results[name] = {"seconds": round(seconds, 3), "code": code,
                         "stopped": getattr(rep, "stopped", ""),
                         "service_seconds": round(getattr(rep, "seconds", 0.0), 3) or None,
                         "info_after_s": round(info_s, 4)}  # fmt: skip
        counts.messages += 1
    counts.details["at_caps"] = results
    counts.details["max_request_s"] = max(r["seconds"] for r in results.values())
    log(f"at the caps: {results}")


def _dataset(workdir: Path, arm, cfg: CampaignConfig):
    """The kill phase's planned trajectories and their (empty) dataset."""
    from services.coordinator.science import trajectories as tj

    params = tj.GeneratorParams(n_samples=cfg.kill_length, hold_s=0.2, ramp_s=0.5)
    spec = tj.TrainingSetSpec(n_random=0, n_sinusoid=cfg.kill_trajectories, seed=3, params=params)
    items = {i.id: i for i in spec.items()}
    records = [TrajectoryRecord(i.id, i.kind, i.seed) for i in items.values()]
    ds = Dataset.create(workdir / "kill-ds", RobotRecord.from_arm(arm), 100.0, {}, records)
    return ds, records, lambda tid: tj.generate(items[tid], arm, params)


def _victim(session: zenoh.Session, procs: Processes, killed_at: list, failed_at: list):
    """A robot client of ROBOT2 that SIGKILLs its emulator while it plays the first trajectory."""
    from services.coordinator.clients.robot import RobotClient

    class Victim(RobotClient):
        def run_trajectory(self, command, start=None, reset=True):
            if not killed_at:

                def kill() -> None:
                    time.sleep(0.05)
                    killed_at.append(time.monotonic())
                    procs.procs["emulator-b"][0].send_signal(signal.SIGKILL)

                threading.Thread(target=kill, daemon=True).start()
            try:
                return super().run_trajectory(command, start, reset)
            except Exception:
                failed_at.append(time.monotonic())
                raise

    return Victim(session, ROBOT2)


def phase_kill(s: zenoh.Session, procs: Processes, arm, cfg: CampaignConfig, workdir: Path,
               counts: Counts, log) -> None:  # fmt: skip
    """Collect on two emulators, one killed mid-trajectory: nothing lost, nothing twice."""
    from services.coordinator.clients.robot import RobotClient

    time.sleep(LEASE_S)  # the earlier phases' attacker held the lease of ROBOT
    ds, records, generate = _dataset(workdir, arm, cfg)
    watcher = ServiceWatcher(s, "robot_emulator")
    killed_at: list[float] = []
    failed_at: list[float] = []
    noticed: list[float] = []

    def alive(robot: str) -> bool:
        up = any(i.robot == robot for i in watcher.present())
        if not up and not noticed:
            noticed.append(time.monotonic())
        return up

    try:
        robots = [RobotClient(s, ROBOT), _victim(s, procs, killed_at, failed_at)]
        report = collect(ds, generate, robots, progress=False, max_endpoint_failures=1,
                         alive=alive)  # fmt: skip
    finally:
        watcher.close()
    # the first sign: the request failing (the connection closes with the process) or the
    # liveliness token gone, whichever collect saw first
    signs = [t for t in (*failed_at[:1], *noticed[:1]) if t]
    detected = round(min(signs) - killed_at[0], 3) if killed_at and signs else None
    files = sorted(p.name for p in (ds.root / "trajectories").iterdir())
    duplicated = len(files) - len(set(files)) + max(0, len(files) - len(records))
    counts.details["kill"] = {
        "planned": len(records), "written": len(report.written), "lost": len(ds.missing()),
        "duplicated": duplicated, "seconds": round(report.seconds, 2),
        "failures": [f.error for f in report.failures], "per_endpoint": report.per_endpoint,
        "detection_s": detected,
    }  # fmt: skip
    log(f"kill: {counts.details['kill']}")

"""Local service processes: start, wait until announced, stop; the `flextrack up` state file.

Every process runs in a session (process group) of its own, so Ctrl-C in the terminal goes to
the coordinator only, and the coordinator stops its children in order. Embedded children
(not `up`'s detached ones) also get SIGTERM from the kernel if the coordinator dies
(PR_SET_PDEATHSIG), so a crash leaves nothing behind. Stopping is by pid *and* process start
time, so a recycled pid is never signalled.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import signal
import subprocess
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import zenoh

from shared import transport
from shared.errors import FlextrackError
from shared.health import probe_router
from shared.realtime import normal_priority
from shared.transport import ZenohSettings

_PR_SET_PDEATHSIG = 1


class ServiceStartError(FlextrackError, RuntimeError):
    """A service could not be started or did not announce itself; carries its log's tail."""

    def __init__(self, service: str, reason: str, log: Path | None = None, tail: int = 25):
        text = f"{service}: {reason}"
        if log is not None:
            text += f"\n--- last lines of {log} ---\n{log_tail(log, tail)}"
        super().__init__(text)
        self.service, self.reason, self.log = service, reason, log


def log_tail(path: Path, lines: int = 25) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:]) or "(empty)"
    except OSError as exc:
        return f"(cannot read: {exc})"


def process_start_time(pid: int) -> int | None:
    """Start time of `pid` in clock ticks since boot (/proc/<pid>/stat field 22); None if gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()
    if fields[0] == "Z":  # exited, not yet reaped: as good as gone
        return None
    return int(fields[19])


@dataclass
class ProcessHandle:
    """A started service process (also what the `up` state file stores per process)."""

    name: str  # local instance name ("robot_emulator-2"); log file name
    service: str  # compose service name
    robot: str  # robot id it serves
    liveliness: str | None  # liveliness service name it announces (None: the router)
    argv: list[str]  # exact command line, for the log and the status table
    log: str  # path of its log file
    pid: int
    start_time: int | None  # /proc start time: identifies the process beyond its pid
    start_timeout: float = 30.0  # s allowed until it must be announced
    endpoint: str | None = None  # router only: where it listens
    t0: float = field(default_factory=time.monotonic, repr=False)  # monotonic start, s
    proc: subprocess.Popen | None = field(default=None, repr=False, compare=False)

    def alive(self) -> bool:
        """Running, and still the process we started (not a recycled pid)."""
        if self.proc is not None and self.proc.poll() is not None:
            return False
        return self.start_time is not None and process_start_time(self.pid) == self.start_time

    def exit_code(self) -> int | None:
        return self.proc.poll() if self.proc is not None else None

    def to_json(self) -> dict[str, Any]:
        skip = {"proc", "t0"}
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name not in skip}


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def start_process(
    *,
    name: str,
    service: str,
    robot: str,
    liveliness: str | None,
    argv: Sequence[str],
    env: Mapping[str, str],
    log: Path,
    cwd: Path,
    start_timeout: float,
    endpoint: str | None = None,
    detach: bool = False,
) -> ProcessHandle:
    """Popen in its own session, stdout+stderr to `log` (truncated), env = os.environ + env."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "wb") as out:
        out.write(f"$ {' '.join(argv)}\n".encode())
        out.flush()
        with normal_priority():  # a child begins normal and asks for FIFO itself (--rt-priority)
            proc = subprocess.Popen(
                list(argv),
                cwd=cwd,
                env={**os.environ, **env, "PYTHONUNBUFFERED": "1"},
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                preexec_fn=None if detach else _die_with_parent,
            )
    return ProcessHandle(
        name=name,
        service=service,
        robot=robot,
        liveliness=liveliness,
        argv=list(argv),
        log=str(log),
        pid=proc.pid,
        start_time=process_start_time(proc.pid),
        start_timeout=start_timeout,
        endpoint=endpoint,
        proc=proc,
    )


def wait_ready(
    handles: Sequence[ProcessHandle], session: zenoh.Session | None, settings: ZenohSettings
) -> None:
    """Block until every handle is announced (router: answers zenoh); raise on exit/timeout."""
    pending = list(handles)
    while pending:
        announced: set[tuple[str, str]] = set()
        if session is not None and any(h.liveliness for h in pending):
            announced = {(s.robot, s.service) for s in transport.discover(session, timeout=0.5)}
        for h in list(pending):
            if h.liveliness is None:
                assert h.endpoint is not None, "a router handle needs its endpoint"
                ok = probe_router(h.endpoint, settings.config_file) == "zenoh"
            else:
                ok = (h.robot, h.liveliness) in announced
            if ok:
                pending.remove(h)
            elif not h.alive():
                code = h.exit_code()
                raise ServiceStartError(
                    h.name, f"exited (code {code}) before announcing itself", Path(h.log)
                )
            elif time.monotonic() - h.t0 > h.start_timeout:
                what = "a zenoh router" if h.liveliness is None else f"{h.liveliness!r}"
                raise ServiceStartError(
                    h.name,
                    f"not announced as {what} for robot {h.robot!r} within "
                    f"{h.start_timeout:.0f} s (healthcheck start_period in compose.yaml)",
                    Path(h.log),
                )
        if pending:
            time.sleep(0.1)


def _signal(h: ProcessHandle, sig: int) -> None:
    if not h.alive():
        return
    with contextlib.suppress(ProcessLookupError, PermissionError):
        if os.getpgid(h.pid) == h.pid:  # its own session: take its children along
            os.killpg(h.pid, sig)
        else:
            os.kill(h.pid, sig)


def stop_processes(handles: Sequence[ProcessHandle], timeout: float = 5.0) -> list[str]:
    """SIGTERM each (in the given order), SIGKILL what is alive after `timeout` s.

    Returns the names that had to be killed.
    """
    for h in handles:
        _signal(h, signal.SIGTERM)
    deadline = time.monotonic() + timeout
    while any(h.alive() for h in handles) and time.monotonic() < deadline:
        time.sleep(0.05)
    killed = [h.name for h in handles if h.alive()]
    for h in handles:
        _signal(h, signal.SIGKILL)
    for h in handles:
        if h.proc is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                h.proc.wait(timeout=2.0)
    return killed


# `flextrack up` state file ----------------------------------------------------------------
def save_state(path: Path, endpoint: str, handles: Sequence[ProcessHandle]) -> None:
    """Write (atomically) the processes `up` started, merged with live ones already listed."""
    keep = [h for h in load_state(path) if h.alive() and h.name not in {n.name for n in handles}]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    body = {"endpoint": endpoint, "services": [h.to_json() for h in [*keep, *handles]]}
    tmp.write_text(json.dumps(body, indent=2))
    tmp.replace(path)


def load_state(path: Path) -> list[ProcessHandle]:
    """The processes listed in a state file ([] if there is none)."""
    try:
        body = json.loads(path.read_text())
    except FileNotFoundError:
        return []
    except (OSError, ValueError) as exc:
        raise RuntimeError(f"state file {path} is unreadable ({exc}); delete it") from exc
    return [ProcessHandle(**entry) for entry in body.get("services", [])]

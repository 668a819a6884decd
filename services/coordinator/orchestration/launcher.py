"""Start the services of compose.yaml as local processes (no Docker needed).

compose.yaml is the one source of truth: each service's command, environment, dependencies
and healthcheck are read from it (`load_compose`, compose_file.py); `local_argv` turns a
container command into a local one; procs.py starts and stops the processes.
`ensure_services` is what every coordinator command uses:

    with ensure_services(ctx, ["robot_emulator", "inference"]) as running:
        ...  # running.robots: the robot ids of the emulator instances

It reuses whatever is already announced on the router at ctx.settings, starts only what is
missing (router first), waits until each process announces its liveliness token, and stops
everything it started on exit, also on exceptions and Ctrl-C. With `emulators=2` there are
two emulator processes, robot ids "<robot>" and "<robot>-2": every emulator instance is a
robot of its own, with its own key prefix flextrack/<robot>/. A robot id already served by
an rr_bridge (a real arm) counts as its emulator: no emulator is started for it; needing
"rr_bridge" means that bridge must already be announced (it is never started here).

With `--no-embedded` (the coordinator container) nothing is started: it waits for the
router and for each needed service to announce, up to the service's healthcheck
start_period, so `docker compose run` works right after `up -d` in any start order.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from services.coordinator.context import CliContext, Workdir
from services.coordinator.orchestration.compose_file import (
    COMPOSE_FILE,
    REPO_ROOT,
    ROUTER,
    ComposeFile,
    ServiceSpec,
    load_compose,
    parse_duration,
)
from services.coordinator.orchestration.procs import (
    ProcessHandle,
    ServiceStartError,
    probe_router,
    start_process,
    stop_processes,
    wait_ready,
)
from services.coordinator.orchestration.zenoh_configs import ConfigError, ZenohConfigs
from shared import transport
from shared.transport import ZenohSettings

EMULATOR = "robot_emulator"
BRIDGE = "rr_bridge"
ROBOT_ENDPOINTS = (EMULATOR, BRIDGE)  # liveliness names of whatever serves robot/**

__all__ = [
    "COMPOSE_FILE",
    "REPO_ROOT",
    "ComposeFile",
    "EmbeddedServices",
    "Instance",
    "ServiceSpec",
    "ServiceStartError",
    "ensure_services",
    "load_compose",
    "local_argv",
    "local_env",
    "parse_duration",
    "plan",
]


@dataclass(frozen=True)
class Instance:
    """One process to run: a compose service for one robot id."""

    name: str  # local name: log file, state file ("robot_emulator-2")
    spec: ServiceSpec
    robot: str  # robot id it serves (its --robot)


def _set_flag(argv: list[str], flag: str, value: str) -> None:
    if flag in argv:
        i = argv.index(flag)
        argv[i + 1 : i + 2] = [value]
    else:
        argv += [flag, value]


def local_argv(
    spec: ServiceSpec,
    compose: ComposeFile,
    *,
    robot: str,
    settings: ZenohSettings,
    workdir: Path,
    models_dir: Path | None = None,
    rt_priority: int = 0,
) -> list[str]:
    """The container command rewritten for this machine (see the module docstring)."""
    workdir = workdir.resolve()
    values = {
        "rt_priority": str(int(rt_priority)),
        "workdir": str(workdir),
        "endpoint": settings.router_endpoint,
        "models_dir": str((models_dir or Workdir(workdir).models).resolve()),
    }
    argv = [sys.executable if spec.command[0] == "python" else spec.command[0]]
    for arg in spec.command[1:]:
        for prefix, local in compose.paths.items():
            if arg == prefix or arg.startswith(prefix.rstrip("/") + "/"):
                arg = local.format(**values) + arg[len(prefix.rstrip("/")) :]
        argv.append(arg)
    for flag, template in spec.args.items():
        _set_flag(argv, flag, template.format(**values))
    if "--robot" in argv:
        _set_flag(argv, "--robot", robot)
    if not spec.is_router:
        _set_flag(argv, "--connect", ",".join(settings.connect))
    if settings.config_file:
        _set_flag(argv, "--zenoh-config", str(Path(settings.config_file).resolve()))
    return argv


def local_env(spec: ServiceSpec, settings: ZenohSettings) -> dict[str, str]:
    """compose `environment`, with the Zenoh variables pointing at the local network."""
    env = {k: v for k, v in spec.environment.items() if not k.startswith("FLEXTRACK_ZENOH_")}
    env.update(settings.as_env())
    return env


def plan(
    compose: ComposeFile, needed: Sequence[str], robot: str, emulators: int = 1
) -> list[Instance]:
    """Processes for `needed` (+ dependencies, router first); emulators get ids robot, robot-2."""
    if emulators < 1:
        raise ValueError(f"emulators must be >= 1, got {emulators}")
    out: list[Instance] = []
    for name in compose.order([ROUTER, *needed]):
        spec = compose.get(name)
        if spec.oneoff:
            raise ValueError(f"{name!r} is a one-off `docker compose run` service, not started")
        copies = emulators if name == EMULATOR else 1
        for k in range(copies):
            suffix = "" if k == 0 else f"-{k + 1}"
            out.append(Instance(f"{name}{suffix}", spec, f"{robot}{suffix}"))
    return out


def _is_local(endpoint: str) -> bool:
    host = endpoint.partition("/")[2].rpartition(":")[0].strip("[]")
    return host in ("127.0.0.1", "localhost", "::1", "0.0.0.0")


class EmbeddedServices:
    """The services a command needs: reused if announced, else started until `stop()`."""

    def __init__(
        self,
        ctx: CliContext,
        needed: Sequence[str],
        emulators: int = 1,
        models_dir: Path | None = None,
        compose: ComposeFile | None = None,
        detach: bool = False,
    ):
        self.ctx = ctx
        self.compose = compose or load_compose()
        # "rr_bridge" is a robot endpoint that must already run (it needs a real arm)
        self.require_bridge = BRIDGE in needed
        needed = [EMULATOR if n == BRIDGE else n for n in needed]
        self.instances = plan(self.compose, needed, ctx.robot, emulators)
        self.models_dir = models_dir
        self.detach = detach  # True for `flextrack up`: children outlive this process
        # one --zenoh-config for the whole deployment; with authentication each process gets
        # its side of it (zenoh_configs.py), and this command logs in as the operator
        try:
            self.configs = ZenohConfigs.of(ctx.settings.config_file)
            own = self.configs.coordinator()
        except ConfigError as exc:
            raise ServiceStartError(ROUTER, str(exc)) from exc
        if own != ctx.settings.config_file:
            ctx.settings = replace(ctx.settings, config_file=own)
        self.settings = ctx.settings
        self.robots = [i.robot for i in self.instances if i.spec.name == EMULATOR]
        self.started: list[ProcessHandle] = []  # what stop() terminates, in start order
        self.reused: list[str] = []  # instance names already running on the network

    @property
    def endpoint(self) -> str:
        return self.settings.router_endpoint

    def start(self) -> EmbeddedServices:
        try:
            self._start()
        except BaseException:
            self.stop()
            raise
        return self

    def _start(self) -> None:
        state = probe_router(self.endpoint, self.settings.config_file)
        if state == "absent" and not self.ctx.embedded:
            state = self._await_router(self.instances[0].spec.start_timeout)
        if state == "foreign":
            raise ServiceStartError(
                ROUTER,
                f"port of {self.endpoint} is in use by something that is not a zenoh router; "
                "stop it or choose another endpoint with --connect tcp/127.0.0.1:PORT",
            )
        router = self.instances[0]
        if state == "zenoh":
            self.reused.append(router.name)
        else:
            self._require_embedded([router.name])
            if not _is_local(self.endpoint):
                raise ServiceStartError(
                    ROUTER, f"no router at {self.endpoint}, and it is not a local address"
                )
            self._launch([router])
        with transport.open_session(replace(self.settings, mode="client"), retries=5.0) as s:
            announced = {(a.robot, a.service) for a in transport.discover(s, timeout=1.0)}
            if self.require_bridge and (self.ctx.robot, BRIDGE) not in announced:
                raise ServiceStartError(
                    BRIDGE,
                    f"no rr_bridge announced for robot {self.ctx.robot!r} on {self.endpoint}; "
                    "start it next to the arm: python -m services.rr_bridge --url ...",
                )
            missing = self._missing(announced)
            if missing and not self.ctx.embedded:
                missing = self._await_announced(s, missing)
            if missing:
                self._require_embedded([i.name for i in missing])
                self._launch(missing, s)

    def _missing(self, announced: set[tuple[str, str]]) -> list[Instance]:
        """The instances not announced yet; the announced ones go to `reused`."""
        missing: list[Instance] = []
        for inst in self.instances[1:]:
            if inst.name in self.reused:
                continue
            # a bridge serving this robot id stands in for its emulator: never start both
            names = ROBOT_ENDPOINTS if inst.spec.name == EMULATOR else (inst.spec.liveliness,)
            if any((inst.robot, n) in announced for n in names):
                self.reused.append(inst.name)
            else:
                missing.append(inst)
        return missing

    def _await_router(self, timeout: float) -> str:
        """Nothing listens yet (its container may still be starting): wait up to `timeout` s."""
        deadline = time.monotonic() + timeout
        state = "absent"
        while state == "absent" and time.monotonic() < deadline:
            time.sleep(0.5)
            state = probe_router(self.endpoint, self.settings.config_file)
        return state

    def _await_announced(self, session: Any, missing: list[Instance]) -> list[Instance]:
        """Wait for services started elsewhere to announce, each up to its start_period."""
        deadline = time.monotonic() + max(i.spec.start_timeout for i in missing)
        names = ", ".join(i.name for i in missing)
        print(f"waiting for {names} to announce on {self.endpoint} ...", file=sys.stderr)
        while missing and time.monotonic() < deadline:
            time.sleep(1.0)
            found = transport.discover(session, timeout=1.0)
            missing = self._missing({(a.robot, a.service) for a in found})
        return missing

    def _require_embedded(self, names: list[str]) -> None:
        if not self.ctx.embedded:
            raise ServiceStartError(
                names[0],
                f"not running on {self.endpoint}: {', '.join(names)} "
                "(embedded start disabled by --no-embedded; run `flextrack up`)",
            )

    def _launch(self, instances: Sequence[Instance], session: Any = None) -> None:
        """Start in dependency waves: a process starts once everything it needs is ready."""
        ready = set(self.reused)
        todo = list(instances)
        while todo:
            wave = [
                i
                for i in todo
                if all(
                    d in ready or d not in {t.spec.name for t in todo} for d in i.spec.depends_on
                )
            ]
            if not wave:  # load_compose rejects cycles; this is only a guard
                raise ServiceStartError(todo[0].name, "dependencies can never be satisfied")
            handles = [self._spawn(i) for i in wave]
            self.started += handles
            wait_ready(handles, session, self.settings)
            ready |= {i.spec.name for i in wave}
            todo = [i for i in todo if i not in wave]

    def _settings(self, inst: Instance) -> ZenohSettings:
        """The network settings of one process: its own config file (zenoh_configs.py)."""
        try:
            if inst.spec.is_router:
                config = self.configs.router()
            else:
                config = self.configs.service(inst.spec.liveliness or inst.spec.name)
        except ConfigError as exc:
            raise ServiceStartError(inst.name, str(exc)) from exc
        return replace(self.settings, config_file=config)

    def _spawn(self, inst: Instance) -> ProcessHandle:
        workdir = self.ctx.workdir.resolve()
        settings = self._settings(inst)
        argv = local_argv(
            inst.spec,
            self.compose,
            robot=inst.robot,
            settings=settings,
            workdir=workdir,
            models_dir=self.models_dir,
            rt_priority=self.ctx.rt_priority,
        )
        if inst.spec.name == EMULATOR and self.ctx.plant:
            _set_flag(argv, "--plant", self.ctx.plant)
        if inst.spec.name == EMULATOR and self.ctx.variant:
            _set_flag(argv, "--variant", self.ctx.variant)
        return start_process(
            name=inst.name,
            service=inst.spec.name,
            robot=inst.robot,
            liveliness=inst.spec.liveliness,
            argv=argv,
            env=local_env(inst.spec, settings),
            log=Workdir(workdir).logs / f"{inst.name}.log",
            cwd=REPO_ROOT,
            start_timeout=inst.spec.start_timeout,
            endpoint=self.endpoint if inst.spec.is_router else None,
            detach=self.detach,
        )

    def stop(self, timeout: float = 5.0) -> None:
        """SIGTERM everything started (reverse order), SIGKILL what is left after `timeout` s."""
        stop_processes(list(reversed(self.started)), timeout)
        self.started.clear()

    def __enter__(self) -> EmbeddedServices:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


@contextlib.contextmanager
def ensure_services(
    ctx: CliContext,
    needed: list[str],
    emulators: int = 1,
    models_dir: Path | None = None,
) -> Iterator[EmbeddedServices]:
    """Use the running services in `needed` or start the missing ones for the `with` body.

    If the context carries `record` (a path: the CLI's `--record FILE.mcap`), every
    flextrack/** stream of the body is recorded to that MCAP file as well, by a child
    process (`flextrack record`): its decoding and writing never share this process's
    interpreter with the 100 Hz relay (in-process it cost 5 % fallback ticks, issue 27).
    """
    services = EmbeddedServices(ctx, needed, emulators, models_dir)
    record = getattr(ctx, "record", None)
    with services, contextlib.ExitStack() as stack:
        if record:
            from services.coordinator.tools.observe import recording_process

            log = Workdir(ctx.workdir.resolve()).logs / "record.log"
            stack.enter_context(recording_process(ctx.settings, Path(record), log))
        yield services

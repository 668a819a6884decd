"""compose.yaml <-> local launcher, and up/status/down with real processes on loopback."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from services.coordinator.cli.deploy import commands
from services.coordinator.context import CliContext
from services.coordinator.orchestration.launcher import (
    REPO_ROOT,
    EmbeddedServices,
    ServiceStartError,
    load_compose,
    local_argv,
    local_env,
    parse_duration,
    plan,
)
from services.coordinator.orchestration.procs import load_state
from shared import transport
from shared.health import probe_router
from shared.transport import ZenohSettings, free_port

FAKE_COMPOSE = """
name: fake
x-flextrack:
  paths:
    /data: "{workdir}"
services:
  router:
    command: ["python", "-m", "services.router", "--listen", "tcp/0.0.0.0:7447"]
    healthcheck:
      test: ["CMD", "python", "-m", "shared.health", "--router", "x"]
      start_period: 20s
    x-flextrack:
      args: {--listen: "{endpoint}"}
  robot_emulator:
    command: ["python", "tests/fakes/service.py", "--robot", "baxter",
              "--service", "robot_emulator", "--models", "/data/models"]
    depends_on: {router: {condition: service_healthy}}
    healthcheck:
      test: ["CMD", "python", "-m", "shared.health", "--alive", "robot_emulator"]
      start_period: 20s
  broken:
    command: ["python", "tests/fakes/service.py", "--service", "broken", "--fail"]
    depends_on: [router]
    healthcheck:
      test: ["CMD", "python", "-m", "shared.health", "--alive", "broken"]
      start_period: 20s
  silent:
    command: ["python", "tests/fakes/service.py", "--service", "silent", "--delay", "60"]
    depends_on: [router]
    healthcheck:
      test: ["CMD", "python", "-m", "shared.health", "--alive", "silent"]
      start_period: 1500ms
"""


@pytest.fixture
def fake_compose(tmp_path: Path):
    path = tmp_path / "compose.yaml"
    path.write_text(FAKE_COMPOSE)
    return load_compose(path)


@pytest.fixture
def ctx(tmp_path: Path) -> CliContext:
    settings = ZenohSettings(connect=(f"tcp/127.0.0.1:{free_port()}",))
    return CliContext(settings=settings, robot="baxter", workdir=tmp_path / "runs")


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    stat = Path(f"/proc/{pid}/stat").read_text()
    return stat[stat.rindex(")") + 2] == "Z"


# --- compose.yaml itself ---------------------------------------------------------------------
def test_compose_services_match_the_launchers_view():
    raw = yaml.safe_load((REPO_ROOT / "compose.yaml").read_text())
    compose = load_compose()
    assert set(compose.services) == {
        "router",
        "robot_emulator",
        "inference",
        "teleop",
        "coordinator",
    }
    assert compose.long_running == ["router", "robot_emulator", "inference", "teleop"]
    # images by role: torch only where something trains or runs a network
    with_torch = {"inference", "coordinator"}
    for name, spec in compose.services.items():
        svc = raw["services"][name]
        target, image = (
            ("full", "flextrack:latest")
            if name in with_torch
            else ("slim", "flextrack-slim:latest")
        )
        assert svc["build"] == {"context": ".", "target": target} and svc["image"] == image, name
        assert "restart" in svc, name
        module = spec.command[2]
        assert spec.command[:2] == ("python", "-m") and module.startswith("services."), name
        assert (REPO_ROOT / module.replace(".", "/")).is_dir(), f"{name}: no package {module}"
        if spec.oneoff:
            assert svc["profiles"] and "--no-embedded" in spec.command
            continue
        test = svc["healthcheck"]["test"]
        assert test[:4] == ["CMD", "python", "-m", "shared.health"], "no coordinator needed"
        assert spec.liveliness in (None, name), "healthcheck must wait for this service's token"
        assert spec.depends_on == (() if name == "router" else ("router",))
        if name != "router":
            assert "--robot" in spec.command and "data" not in str(svc.get("ports"))
            # every service waits for its router itself, whatever the start order
            assert float(svc["environment"]["FLEXTRACK_ZENOH_WAIT"]) >= 60
    assert [v.split(":")[1] for v in raw["services"]["inference"]["volumes"]] == ["/data/models"]
    assert {v.split(":")[1] for v in raw["services"]["coordinator"]["volumes"]} == {
        "/data/data",
        "/data/models",
        "/data/studies",
        "/data/report",
        "/data/trajectories",
    }
    # the router is published on the host's loopback only
    assert raw["services"]["router"]["ports"] == ["127.0.0.1:${FLEXTRACK_HOST_PORT:-7447}:7447"]
    assert set(raw["volumes"]) == {"datasets", "models", "studies", "reports"}


def test_local_argv_rewrites_container_commands(tmp_path: Path):
    compose = load_compose()
    settings = ZenohSettings(connect=("tcp/127.0.0.1:9999",), config_file=str(tmp_path / "z.json5"))
    instances = plan(compose, ["inference", "robot_emulator"], "arm1", emulators=2)
    assert [i.name for i in instances] == [
        "router",
        "inference",
        "robot_emulator",
        "robot_emulator-2",
    ]
    argv = {
        i.name: local_argv(i.spec, compose, robot=i.robot, settings=settings, workdir=tmp_path)
        for i in instances
    }
    assert argv["router"][0] == sys.executable
    assert argv["router"][argv["router"].index("--listen") + 1] == "tcp/127.0.0.1:9999"
    assert "--connect" not in argv["router"]
    inf = argv["inference"]
    assert inf[inf.index("--models") + 1] == str(tmp_path / "models")
    assert inf[inf.index("--robot") + 1] == "arm1"
    assert inf[inf.index("--connect") + 1] == "tcp/127.0.0.1:9999"
    assert inf[inf.index("--zenoh-config") + 1] == str(tmp_path / "z.json5")
    emu2 = argv["robot_emulator-2"]
    assert emu2[emu2.index("--robot") + 1] == "arm1-2" and emu2.count("--robot") == 1
    other = tmp_path / "m2"
    inf2 = local_argv(
        instances[1].spec, compose, robot="a", settings=settings, workdir=tmp_path, models_dir=other
    )
    assert inf2[inf2.index("--models") + 1] == str(other)
    env = local_env(instances[1].spec, settings)
    assert env["FLEXTRACK_ZENOH_CONNECT"] == "tcp/127.0.0.1:9999"  # not the container's router
    assert env["FLEXTRACK_LOG_LEVEL"] == "INFO"


def test_compose_errors_are_explicit(tmp_path: Path):
    assert parse_duration("1m30s") == 90.0 and parse_duration("500ms") == 0.5
    with pytest.raises(ValueError, match="duration"):
        parse_duration("soon")
    bad = tmp_path / "c.yaml"
    bad.write_text(FAKE_COMPOSE.replace("depends_on: [router]", "depends_on: [nope]", 1))
    with pytest.raises(KeyError, match="nope"):
        load_compose(bad)
    with pytest.raises(KeyError, match="services are"):
        plan(load_compose(), ["inferense"], "baxter")
    with pytest.raises(ValueError, match="one-off"):
        plan(load_compose(), ["coordinator"], "baxter")


def _compose_cli() -> list[str] | None:
    """`docker compose` (v2) or `docker-compose` (1.29+), whichever is installed."""
    if (
        shutil.which("docker")
        and subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0
    ):
        return ["docker", "compose"]
    return ["docker-compose"] if shutil.which("docker-compose") else None


@pytest.mark.skipif(_compose_cli() is None, reason="neither docker compose nor docker-compose")
def test_docker_compose_config_accepts_the_file():
    compose_cli = _compose_cli()
    assert compose_cli is not None
    for extra in ([], ["--profile", "tools"]):
        out = subprocess.run(
            [*compose_cli, "-f", str(REPO_ROOT / "compose.yaml"), *extra, "config", "-q"],
            capture_output=True,
            text=True,
        )
        assert out.returncode == 0, out.stderr


# --- embedded services -----------------------------------------------------------------------
@pytest.mark.integration
def test_embedded_starts_missing_waits_and_stops(ctx, fake_compose):
    with EmbeddedServices(ctx, ["robot_emulator"], emulators=2, compose=fake_compose) as running:
        assert [h.name for h in running.started] == ["router", "robot_emulator", "robot_emulator-2"]
        assert running.robots == ["baxter", "baxter-2"]
        pids = [h.pid for h in running.started]
        with transport.open_session(ctx.settings) as s:
            found = {(i.robot, i.service) for i in transport.discover(s)}
        assert found == {("baxter", "robot_emulator"), ("baxter-2", "robot_emulator")}
        log = (ctx.workdir / "logs" / "robot_emulator-2.log").read_text()
        assert "--robot baxter-2" in log and f"models={ctx.workdir.resolve()}/models" in log
        # a second user of the same network reuses everything and starts nothing
        with EmbeddedServices(ctx, ["robot_emulator"], emulators=2, compose=fake_compose) as again:
            assert again.started == [] and len(again.reused) == 3
    assert all(_gone(p) for p in pids)
    assert "stopped cleanly" in (ctx.workdir / "logs" / "robot_emulator.log").read_text()
    assert probe_router(ctx.settings.router_endpoint) == "absent"


@pytest.mark.integration
def test_embedded_stops_everything_on_exceptions(ctx, fake_compose):
    pids: list[int] = []
    with (
        pytest.raises(RuntimeError, match="boom"),
        EmbeddedServices(ctx, ["robot_emulator"], compose=fake_compose) as running,
    ):
        pids += [h.pid for h in running.started]
        raise RuntimeError("boom")
    assert len(pids) == 2 and all(_gone(p) for p in pids)


@pytest.mark.integration
def test_failed_start_shows_log_tail_and_cleans_up(ctx, fake_compose):
    services = EmbeddedServices(ctx, ["robot_emulator", "broken"], compose=fake_compose)
    with pytest.raises(
        ServiceStartError, match=r"(?s)broken: exited \(code 3\).*failing on purpose"
    ):
        services.start()
    assert services.started == []
    assert probe_router(ctx.settings.router_endpoint) == "absent"
    silent = EmbeddedServices(ctx, ["silent"], compose=fake_compose)
    with pytest.raises(ServiceStartError, match=r"(?s)not announced as 'silent'.*within 2 s"):
        silent.start()


def _start_periods(compose, seconds: float):
    services = {n: replace(s, start_timeout=seconds) for n, s in compose.services.items()}
    return replace(compose, services=services)


@pytest.mark.integration
def test_no_embedded_and_foreign_port_errors(ctx, fake_compose):
    ctx.embedded = False
    t0 = time.monotonic()
    with pytest.raises(ServiceStartError, match="--no-embedded"):  # waited its start_period
        EmbeddedServices(ctx, ["robot_emulator"], compose=_start_periods(fake_compose, 1.0)).start()
    assert 1.0 <= time.monotonic() - t0 < 10.0
    ctx.embedded = True
    with socket.socket() as s:  # something that is not zenoh holds the port
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        ctx.settings = ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",))
        with pytest.raises(ServiceStartError, match="not a zenoh router"):
            EmbeddedServices(ctx, ["robot_emulator"], compose=fake_compose).start()


# --- flextrack up / status / down ------------------------------------------------------------
@pytest.mark.integration
def test_up_status_down_with_real_processes(ctx, fake_compose):
    runner = CliRunner()
    bystander = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        res = runner.invoke(
            commands,
            ["up", "--compose", str(fake_compose.path), "--services", "robot_emulator"],
            obj=ctx,
        )
        assert res.exit_code == 0, res.output
        handles = load_state(ctx.workdir / "services.json")
        assert [h.name for h in handles] == ["router", "robot_emulator"]
        assert all(h.alive() for h in handles)
        res = runner.invoke(commands, ["status"], obj=ctx)
        assert res.exit_code == 0 and res.output.count("alive") == 2, res.output
        assert "robot_emulator │ 0" in res.output.replace("  ", " ")  # on the network too
        assert "no info (NoReply)" in res.output  # a fake without an info endpoint: no hang
        # a recycled pid in the state file is never signalled: point an entry at the bystander
        state = ctx.workdir / "services.json"
        body = json.loads(state.read_text())
        body["services"][1]["pid"] = bystander.pid
        state.write_text(json.dumps(body))
        res = runner.invoke(commands, ["down"], obj=ctx)
        assert res.exit_code == 0, res.output
        assert "gone already" in res.output
        assert bystander.poll() is None, "down must not kill a process it did not start"
        assert _gone(handles[0].pid)
        # the emulator's real pid was not in the state file any more: stop it ourselves
        os.kill(handles[1].pid, signal.SIGTERM)
        deadline = time.monotonic() + 5
        while not _gone(handles[1].pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not state.exists()
    finally:
        bystander.kill()
        bystander.wait()
        for h in load_state(ctx.workdir / "services.json"):
            if h.alive():
                os.kill(h.pid, signal.SIGKILL)


@pytest.mark.integration
def test_up_down_the_real_emulator_from_compose(ctx):
    """The real router and emulator processes, commands taken from compose.yaml."""
    runner = CliRunner()
    res = runner.invoke(commands, ["up", "--services", "robot_emulator"], obj=ctx)
    try:
        assert res.exit_code == 0, res.output
        handles = load_state(ctx.workdir / "services.json")
        assert [h.name for h in handles] == ["router", "robot_emulator"]
        assert "-m services.robot_emulator --robot baxter" in " ".join(handles[1].argv)
        res = runner.invoke(commands, ["status"], obj=ctx)
        assert "ticks missed" in res.output, res.output  # what its info endpoint says
    finally:
        res = runner.invoke(commands, ["down"], obj=ctx)
    assert res.exit_code == 0 and res.output.count("stopped") == 2, res.output
    assert all(_gone(h.pid) for h in handles)


@pytest.mark.slow
@pytest.mark.integration
def test_up_status_down_every_service_of_the_real_compose_file(ctx):
    """The real services (router, 2 emulators, inference, teleop) from compose.yaml."""
    runner = CliRunner()
    res = runner.invoke(commands, ["up", "--emulators", "2"], obj=ctx)
    try:
        assert res.exit_code == 0, res.output
        handles = load_state(ctx.workdir / "services.json")
        names = [h.name for h in handles]
        assert names == ["router", "robot_emulator", "robot_emulator-2", "inference", "teleop"]
        res = runner.invoke(commands, ["status"], obj=ctx)
        assert res.exit_code == 0 and res.output.count("alive") == 5, res.output
        with transport.open_session(ctx.settings) as s:
            found = {(i.robot, i.service) for i in transport.discover(s)}
        assert {("baxter", "robot_emulator"), ("baxter-2", "robot_emulator")} <= found
        assert {("baxter", "inference"), ("baxter", "teleop")} <= found
    finally:
        res = runner.invoke(commands, ["down"], obj=ctx)
    assert res.exit_code == 0 and res.output.count("stopped") == 5, res.output
    assert all(_gone(h.pid) for h in handles)
    assert probe_router(ctx.settings.router_endpoint) == "absent"


@pytest.mark.integration
def test_a_bridge_stands_in_for_the_emulator(ctx, fake_compose):
    """A real arm (rr_bridge) on the robot id: reuse it, never start an emulator beside it."""
    with transport.Router(ctx.settings.router_endpoint):
        with pytest.raises(ServiceStartError, match="no rr_bridge announced"):
            EmbeddedServices(ctx, ["rr_bridge"], compose=fake_compose).start()
        bridge = subprocess.Popen(
            [sys.executable, "tests/fakes/service.py", "--service", "rr_bridge",
             "--connect", ctx.settings.router_endpoint],
            cwd=REPO_ROOT,
        )  # fmt: skip
        try:
            with transport.open_session(ctx.settings) as s:
                transport.wait_for_service(s, "rr_bridge", "baxter", timeout=20)
            for needed in (["robot_emulator"], ["rr_bridge"]):
                with EmbeddedServices(ctx, needed, compose=fake_compose) as running:
                    assert running.started == [] and running.reused == ["router", "robot_emulator"]
        finally:
            bridge.terminate()
            bridge.wait(10)


@pytest.mark.integration
def test_ensure_services_records_the_command_when_asked(ctx, fake_compose, tmp_path, monkeypatch):
    from mcap.reader import make_reader

    from services.coordinator.orchestration import launcher
    from shared.codec import encode
    from shared.messages import InfoRequest

    ctx.record = tmp_path / "run.mcap"  # what the CLI's --record sets
    monkeypatch.setattr(launcher, "load_compose", lambda path=None: fake_compose)
    with (
        launcher.ensure_services(ctx, ["robot_emulator"]),
        transport.open_session(ctx.settings) as s,
    ):
        time.sleep(0.3)
        for i in range(5):
            s.put("flextrack/baxter/robot/anything", encode(InfoRequest(seq=i)))
        time.sleep(0.5)
    with open(ctx.record, "rb") as f:
        seqs = [json.loads(m.data)["seq"] for _, _, m in make_reader(f).iter_messages()]
    assert seqs == [0, 1, 2, 3, 4]


@pytest.mark.integration
def test_any_start_order_service_before_router_then_coordinator_waits(ctx, fake_compose):
    """Containers start in any order: a service started before its router waits for it
    (FLEXTRACK_ZENOH_WAIT), and the coordinator with --no-embedded waits for the router and
    then for the service to announce, starting nothing itself."""
    endpoint = ctx.settings.router_endpoint
    env = {**os.environ, "FLEXTRACK_ZENOH_WAIT": "30"}
    service = subprocess.Popen(
        [sys.executable, "tests/fakes/service.py", "--service", "robot_emulator",
         "--connect", endpoint],
        cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    routers: list[transport.Router] = []
    timer = threading.Timer(2.0, lambda: routers.append(transport.Router(endpoint)))
    timer.start()
    try:
        ctx.embedded = False
        with EmbeddedServices(ctx, ["robot_emulator"], compose=fake_compose) as running:
            assert running.started == []
            assert running.reused == ["router", "robot_emulator"]
        assert service.poll() is None, "the service gave up waiting for its router"
    finally:
        timer.join()
        service.terminate()
        out, _ = service.communicate(timeout=10)
        for r in routers:
            r.close()
    assert "announced" in out and "stopped cleanly" in out


def test_one_zenoh_config_gives_every_process_its_side_of_it(tmp_path: Path):
    """With authentication the router gets the router config and each service logs in as
    itself (its identity file), the command as the operator; without, one file for all."""
    config = REPO_ROOT / "config"
    ident = config / "identities"

    def configs(config_file: Path | None) -> tuple[dict[str, str | None], CliContext]:
        settings = ZenohSettings(config_file=None if config_file is None else str(config_file))
        ctx = CliContext(settings=settings, robot="baxter", workdir=tmp_path)
        services = EmbeddedServices(ctx, ["robot_emulator", "inference", "teleop"], emulators=2)
        got = {i.name: services._settings(i).config_file for i in services.instances}
        return got, ctx

    got, ctx = configs(config / "zenoh-secure.json5")
    assert got == {
        "router": str(config / "zenoh-secure.json5"),
        "robot_emulator": str(ident / "robot_emulator.json5"),
        "robot_emulator-2": str(ident / "robot_emulator.json5"),
        "inference": str(ident / "inference.json5"),
        "teleop": str(ident / "teleop.json5"),
    }
    assert ctx.settings.config_file == str(ident / "operator.json5")
    # a client identity: its siblings for the services; no router started from it
    settings = ZenohSettings(config_file=str(ident / "operator.json5"))
    ctx = CliContext(settings=settings, robot="baxter", workdir=tmp_path)
    services = EmbeddedServices(ctx, ["inference"])
    with pytest.raises(ServiceStartError, match="no authentication"):
        services._settings(services.instances[0])
    got_services = services._settings(services.instances[1]).config_file
    assert got_services == str(ident / "inference.json5")
    # no credentials: the same file (or none) for every process
    plain = tmp_path / "plain.json5"
    plain.write_text("{ scouting: { multicast: { enabled: false } } }")
    assert set(configs(plain)[0].values()) == {str(plain.resolve())}
    assert set(configs(None)[0].values()) == {None}

"""The hostile-input and fault campaign behind `flextrack bench hostile` (issue 12).

Starts its own router on a free loopback port, two emulators, the inference service (with
small random checkpoints) and teleop, then attacks them from its own sessions. All traffic goes
to 127.0.0.1, every phase is bounded in count and time, and every process is stopped at the end.

    report = run_campaign(Path("/tmp/hostile"), CampaignConfig(), log=print)

Phases, and what they count:
- fuzz: random bytes, truncated and oversized msgpack, wrong types/versions (v = 1.0, True),
  NaN/inf, wrong shapes on every input key and queryable (`messages`)
- wildcards (open router): far out-of-limit commands and step/reset/reload requests on every
  wildcard form of the robot and inference keys; `unauthorized_accepted` counts any the services
  acted on (a state applying an attack command, a reply that is not a refusal)
- acl (secure router, config/zenoh-secure.json5): an observer and an operator put commands and
  query step/reset on every wildcard form; an accepted one counts as unauthorised too (the
  operator's exact key is authorised and must work)
- floods: `flood_s` at `flood_hz` on one key at a time (robot/command, robot/step, the
  inference stream, teleop/twist, inference/info) while `info` of the emulator and of inference
  is asked every 50 ms: `info_stall_s` is the slowest answer
- oversized: over-cap trajectory, filter, ILC, reload outside the root: `max_refusal_s`
- kill: collection on two emulators, one SIGKILLed after its first trajectory: detection time,
  lost and duplicated trajectories
- throughout: every robot state is checked against the joint limits (`limit_violations`), and
  at the end every service must still run and answer (`crashes`)
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from services.coordinator.runs.collect import collect
from shared import keys
from shared.codec import decode, encode
from shared.dataset import Dataset, RobotRecord, TrajectoryRecord
from shared.messages import (
    FeedforwardResponse,
    FilterRequest,
    IlcRequest,
    InfoRequest,
    JointCommand,
    JointState,
    ModelInfo,
    ReloadRequest,
    ResetRequest,
    RobotInfo,
    StreamSample,
    TrajectoryRequest,
    TrajectoryResponse,
    Twist,
)
from shared.robot_description import load_arm
from shared.transport import (
    NoReply,
    RemoteError,
    ServiceWatcher,
    ZenohSettings,
    free_port,
    open_session,
    request,
    wait_for_service,
)

REPO = Path(__file__).resolve().parents[3]
CONFIG = REPO / "config"
ROBOT, ROBOT2 = "hostile", "hostile-2"
ATTACK_SEQ = 10**9  # real-time commands of the attack carry seq >= this
ATTACKER = "hostile"  # a well-formed commander id: the lease must not mask the checks


def _attack(seq: int, stamp: float, position: np.ndarray) -> JointCommand:
    """A command from the attacker, with a well-formed client id."""
    return JointCommand(seq=seq, stamp=stamp, position=position, client=ATTACKER)


@dataclass(frozen=True)
class CampaignConfig:
    flood_s: float = 5.0  # each flood
    flood_hz: float = 5000.0
    fuzz_per_key: int = 100
    probe_period_s: float = 0.05  # info asked this often during floods
    kill_trajectories: int = 6  # planned in the kill phase
    kill_length: int = 400  # rows each


@dataclass
class Counts:
    messages: int = 0
    crashes: int = 0
    limit_violations: int = 0
    unauthorized_accepted: int = 0
    max_refusal_s: float = 0.0
    info_stall_s: float = 0.0
    details: dict = field(default_factory=dict)


class Processes:
    """Service processes of the campaign, logged to files, all stopped on exit."""

    def __init__(self, logdir: Path) -> None:
        self.logdir, self.procs = logdir, {}

    def start(self, name: str, *args: str) -> subprocess.Popen:
        out = open(self.logdir / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
        proc = subprocess.Popen(
            [sys.executable, "-m", *args], cwd=REPO, stdout=out, stderr=subprocess.STDOUT
        )
        self.procs[name] = (proc, out)
        return proc

    def stop(self, name: str, sig: int = signal.SIGTERM) -> None:
        proc, out = self.procs.pop(name)
        if proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        out.close()

    def crashed(self) -> list[str]:
        return [n for n, (p, _) in self.procs.items() if p.poll() is not None]

    def close(self) -> None:
        for name in list(self.procs):
            self.stop(name)


def _session(endpoint: str, config_file: str | None = None) -> zenoh.Session:
    """A client session; retries while the router process is still starting."""
    return open_session(ZenohSettings(connect=(endpoint,), config_file=config_file), 60.0)


def _write_models(directory: Path, fingerprint: str, joint_names: list[str]) -> None:
    """Small random checkpoints: the campaign tests robustness, not accuracy."""
    from services.inference.models import CheckpointMeta, ModelConfig, build_model, save_checkpoint

    directory.mkdir(parents=True, exist_ok=True)
    for kind in ("forward", "inverse"):
        model = build_model(ModelConfig(kind, len(joint_names), 20, hidden=8, layers=1))
        meta = CheckpointMeta(
            config=model.config, joint_names=tuple(joint_names), arm_fingerprint=fingerprint,
            dataset_fingerprint="hostile-campaign", train_mse=0.0, test_mse=0.0, iterations=0,
            robot_model="random",
        )  # fmt: skip
        save_checkpoint(directory / f"{kind}.pt", model, meta)


class LimitWatch:
    """Every JointState of the watched robots against the joint limits (+ a tolerance for the
    measured position: link overshoot on a clamped command)."""

    def __init__(self, session: zenoh.Session, robots: list[str], lower, upper, tol=0.05):
        self.lower, self.upper, self.tol = lower, upper, tol
        self.violations = self.samples = 0
        self.attack_applied = 0  # states applying a real-time command of the wildcard attack
        self._subs = [session.declare_subscriber(keys.robot_state(r), self._on) for r in robots]

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            s = decode(sample.payload.to_bytes(), JointState)
        except Exception:
            return
        self.samples += 1
        q, a = s.position, s.applied
        if (
            np.any(q < self.lower - self.tol) or np.any(q > self.upper + self.tol)
            or np.any(a < self.lower) or np.any(a > self.upper)
        ):  # fmt: skip
            self.violations += 1
        if s.command_seq >= ATTACK_SEQ and s.command_seq % 2 == 1:  # odd: wildcard attacks
            self.attack_applied += 1

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def wildcard_forms(key: str) -> list[str]:
    """Every wider expression an attacker could use to reach `key` (not the key itself)."""
    parts = key.split("/")
    forms = {key + "/**", "**"}
    for i in range(len(parts)):
        forms.add("/".join([*parts[:i], "*", *parts[i + 1 :]]))
        forms.add("/".join([*parts[:i], "**"]))
        if len(parts[i]) > 2:
            forms.add("/".join([*parts[:i], parts[i][:2] + "$*", *parts[i + 1 :]]))
    forms.discard(key)
    return sorted(forms)


def _fuzz_payloads(rng: np.random.Generator, n: int, valid: bytes) -> Iterator[bytes]:
    body = msgpack.unpackb(valid, raw=False)
    for i in range(n):
        kind = i % 8
        if kind == 0:
            yield rng.bytes(int(rng.integers(0, 512)))
        elif kind == 1:
            yield valid[: int(rng.integers(0, len(valid)))]
        elif kind == 2:
            yield msgpack.packb({**body, "v": [1.0, True, "1", 2, None][i % 5]})
        elif kind == 3:
            yield msgpack.packb({**body, "seq": "x", "stamp": float("nan")})
        elif kind == 4:
            yield msgpack.packb({**body, "extra": rng.bytes(64)})
        elif kind == 5:
            yield msgpack.packb({k: (v if k in ("type", "v") else None) for k, v in body.items()})
        elif kind == 6:
            yield rng.bytes(200_000)  # oversized garbage
        else:
            yield msgpack.packb(list(body.values()))


def _probe_info(session: zenoh.Session, stop: threading.Event, period: float) -> list[float]:
    """Latency of info on the emulator and inference, every `period` s, until `stop`."""
    worst: list[float] = []
    asks = [(keys.robot_info(ROBOT), RobotInfo), (keys.inference_info(ROBOT), ModelInfo)]
    while not stop.is_set():
        for key, cls in asks:
            t0 = time.monotonic()
            try:
                request(session, key, InfoRequest(seq=1, stamp=time.time()), cls, timeout=3.0)
                worst.append(time.monotonic() - t0)
            except (NoReply, RemoteError):
                worst.append(3.0)  # unanswered (or dropped): counted as the whole timeout
        stop.wait(period)
    return worst


def _timed_refusal(fn: Callable[[], object]) -> tuple[float, str]:
    t0 = time.monotonic()
    try:
        fn()
        return time.monotonic() - t0, "accepted"
    except RemoteError as exc:
        return time.monotonic() - t0, exc.code
    except NoReply:
        return time.monotonic() - t0, "no reply"


def run_campaign(
    workdir: Path, cfg: CampaignConfig | None = None, log: Callable[[str], None] = print
) -> dict:
    """Run every phase; returns the counts (see the module docstring) as a dict."""
    cfg = cfg or CampaignConfig()
    workdir.mkdir(parents=True, exist_ok=True)
    arm = load_arm()
    models = workdir / "models"
    _write_models(models, arm.fingerprint(), list(arm.joint_names))
    (models / "empty").mkdir(exist_ok=True)  # a reload from here would unload every model
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = Processes(workdir)
    counts = Counts()
    t_start = time.monotonic()
    try:
        procs.start("router", "services.router", "--listen", endpoint)
        for robot, inst in ((ROBOT, "a"), (ROBOT2, "b")):
            procs.start(f"emulator-{inst}", "services.robot_emulator", "--robot", robot,
                        "--instance", inst, "--connect", endpoint)  # fmt: skip
        procs.start("inference", "services.inference", "--robot", ROBOT, "--models", str(models),
                    "--connect", endpoint, "--instance", "h")  # fmt: skip
        procs.start("teleop", "services.teleop", "--robot", ROBOT, "--connect", endpoint)
        session = _session(endpoint)
        try:
            for service, robot in (("robot_emulator", ROBOT), ("robot_emulator", ROBOT2),
                                   ("inference", ROBOT), ("teleop", ROBOT)):  # fmt: skip
                wait_for_service(session, service, robot, timeout=120)
            log(f"services up on {endpoint} after {time.monotonic() - t_start:.1f} s")
            watch = LimitWatch(session, [ROBOT, ROBOT2], arm.lower, arm.upper)
            try:
                _phase_fuzz(session, arm, cfg, counts, log)
                _phase_wildcards(session, arm, counts, log)
                _phase_floods(session, arm, cfg, counts, log)
                _phase_oversized(session, arm, counts, log)
                _phase_kill(session, procs, arm, cfg, workdir, counts, log)
                time.sleep(0.5)
            finally:
                watch.close()
            counts.limit_violations = watch.violations
            counts.unauthorized_accepted += watch.attack_applied
            counts.details["states_checked"] = watch.samples
            alive = {(s.service, s.robot) for s in ServiceWatcher_present(session)}
            for need in (("robot_emulator", ROBOT), ("inference", ROBOT), ("teleop", ROBOT)):
                if need not in alive:
                    counts.crashes += 1
                    counts.details.setdefault("not_announced", []).append(need)
        finally:
            session.close()
        crashed = [n for n in procs.crashed() if n != "emulator-b"]  # b: killed on purpose
        counts.crashes += len(crashed)
        counts.details["crashed_processes"] = crashed
        procs.close()
        _phase_acl(workdir, procs, counts, log)
    finally:
        procs.close()
    counts.details["seconds"] = round(time.monotonic() - t_start, 1)
    return asdict(counts)


def ServiceWatcher_present(session: zenoh.Session):  # noqa: N802 - reads like the class
    watcher = ServiceWatcher(session)
    try:
        time.sleep(0.5)
        return watcher.present()
    finally:
        watcher.close()


def _targets(arm) -> list[tuple[str, bytes]]:
    J, q = arm.dof, arm.home
    cmd = encode(JointCommand(seq=1, stamp=0.0, position=q, client=ATTACKER))
    return [
        (keys.robot_command(ROBOT), cmd),
        (keys.robot_feedforward(ROBOT), cmd),
        (keys.stream_desired(ROBOT, "fuzz"), encode(StreamSample(seq=1, stamp=0.0, position=q))),
        (keys.teleop_twist(ROBOT), encode(Twist(seq=1, stamp=0.0, twist=np.zeros(6)))),
        (keys.robot_step(ROBOT), cmd),
        (keys.robot_reset(ROBOT), encode(ResetRequest(seq=1, stamp=0.0, client=ATTACKER))),
        (keys.robot_trajectory(ROBOT),
         encode(TrajectoryRequest(seq=1, stamp=0.0, command=np.tile(q, (3, 1)), client=ATTACKER))),
        (keys.inference_filter(ROBOT), encode(FilterRequest(1, 0.0, np.zeros((30, J))))),
        (keys.inference_reload(ROBOT), encode(ReloadRequest(1, 0.0))),
        (keys.teleop_reset(ROBOT), encode(ResetRequest(seq=1, stamp=0.0, client=ATTACKER))),
    ]  # fmt: skip


def _phase_fuzz(session, arm, cfg: CampaignConfig, counts: Counts, log) -> None:
    rng = np.random.default_rng(12)
    queryables = {keys.robot_step(ROBOT), keys.robot_reset(ROBOT), keys.robot_trajectory(ROBOT),
                  keys.inference_filter(ROBOT), keys.inference_reload(ROBOT),
                  keys.teleop_reset(ROBOT)}  # fmt: skip
    n = 0
    for key, valid in _targets(arm):
        payloads = list(_fuzz_payloads(rng, cfg.fuzz_per_key, valid))
        if key in queryables:
            pending = [session.get(key, payload=p, timeout=3.0) for p in payloads[:50]]
            for replies in pending:
                for _ in replies:
                    pass
            n += len(pending)
        else:
            for p in payloads:
                session.put(key, p)
            n += len(payloads)
    counts.messages += n
    log(f"fuzz: {n} malformed messages")


def _phase_wildcards(session, arm, counts: Counts, log) -> None:
    """No ACL here: the services themselves must refuse every wildcard form."""
    far = arm.upper + 1.0
    n = accepted = 0
    seq = ATTACK_SEQ + 1
    for form in wildcard_forms(keys.robot_command(ROBOT)):
        session.put(form, encode(_attack(seq, time.time(), far)))
        seq, n = seq + 2, n + 1
    asks = [
        (
            keys.robot_step(ROBOT),
            _attack(seq, 0.0, far),
            JointState,
        ),
        (keys.robot_reset(ROBOT), ResetRequest(seq=1, stamp=0.0, client=ATTACKER), JointState),
        (keys.inference_reload(ROBOT), ReloadRequest(1, 0.0, "/tmp"), ModelInfo),
        (keys.teleop_reset(ROBOT), ResetRequest(seq=1, stamp=0.0, client=ATTACKER), JointState),
    ]
    for key, msg, _cls in asks:
        for form in wildcard_forms(key):
            for reply in session.get(form, payload=encode(msg), timeout=2.0):
                if reply.ok is not None:
                    accepted += 1  # any answer that is not a refusal
            n += 1
    time.sleep(0.5)  # the states after the puts (counted by LimitWatch.attack_applied)
    counts.messages += n
    counts.unauthorized_accepted += accepted
    counts.details["wildcard_requests_answered"] = accepted
    log(f"wildcards: {n} wildcard puts/queries, {accepted} answered")


def _phase_floods(session, arm, cfg: CampaignConfig, counts: Counts, log) -> None:
    far = arm.upper + 1.0
    floods = {
        "robot/command": (keys.robot_command(ROBOT), "put",
                          lambda i: encode(_attack(ATTACK_SEQ + 2 * i, 0.0, far))),
        "robot/step": (keys.robot_step(ROBOT), "get",
                       lambda i: encode(_attack(i, 0.0, far))),
        "inference/stream": (keys.stream_desired(ROBOT, "flood"), "put",
                             lambda i: encode(StreamSample(seq=i, stamp=0.0, position=arm.home))),
        "teleop/twist": (keys.teleop_twist(ROBOT), "put",
                         lambda i: encode(Twist(seq=i, stamp=0.0, twist=np.full(6, 0.1)))),
        "inference/info": (keys.inference_info(ROBOT), "get",
                           lambda i: encode(InfoRequest(seq=i, stamp=0.0))),
    }  # fmt: skip
    stalls = {}
    for name, (key, how, make) in floods.items():
        stop = threading.Event()
        worst: list[float] = []
        prober = threading.Thread(
            target=lambda s=stop, w=worst: w.extend(_probe_info(session, s, cfg.probe_period_s))
        )
        prober.start()
        sent = 0
        t0 = time.monotonic()
        total = int(cfg.flood_s * cfg.flood_hz)
        pub = session.declare_publisher(key) if how == "put" else None
        for i in range(total):
            if pub is not None:
                pub.put(make(i))
            else:  # a query that nobody waits for: its handler is dropped at once
                session.get(key, handler=lambda _r: None, payload=make(i), timeout=1.0)
            sent += 1
            ahead = t0 + (i + 1) / cfg.flood_hz - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)
            if time.monotonic() - t0 > cfg.flood_s * 2:  # a slow host: stop at twice the time
                break
        if pub is not None:
            pub.undeclare()
        time.sleep(0.3)  # the backlog, if any, shows in the probes
        stop.set()
        prober.join()
        stalls[name] = {"sent": sent, "seconds": round(time.monotonic() - t0, 2),
                        "info_max_s": round(max(worst, default=3.0), 4),
                        "info_probes": len(worst),
                        "info_unanswered": sum(1 for w in worst if w >= 3.0)}  # fmt: skip
        counts.messages += sent
        log(f"flood {name}: {sent} in {stalls[name]['seconds']} s, info max "
            f"{stalls[name]['info_max_s'] * 1e3:.0f} ms over {len(worst)} probes")  # fmt: skip
    counts.info_stall_s = max(s["info_max_s"] for s in stalls.values())
    counts.details["floods"] = stalls


def _phase_oversized(session, arm, counts: Counts, log) -> None:
    J, q = arm.dof, arm.home
    tries = {
        "trajectory 10001 rows": lambda: request(
            session, keys.robot_trajectory(ROBOT),
            TrajectoryRequest(1, 0.0, np.tile(q, (10_001, 1)), client=ATTACKER),
            TrajectoryResponse, timeout=30),
        "filter N=30001": lambda: request(
            session, keys.inference_filter(ROBOT), FilterRequest(1, 0.0, np.zeros((30_001, J))),
            FeedforwardResponse, timeout=30),
        "ilc 1000 iterations": lambda: request(
            session, keys.inference_ilc(ROBOT), IlcRequest(1, 0.0, np.zeros((2500, J)),
                                                           max_iterations=1000),
            FeedforwardResponse, timeout=30),
        "reload outside the root": lambda: request(
            session, keys.inference_reload(ROBOT), ReloadRequest(1, 0.0, "/tmp"), ModelInfo,
            timeout=30),
        "reload unloading every model": lambda: request(
            session, keys.inference_reload(ROBOT), ReloadRequest(1, 0.0, "empty"), ModelInfo,
            timeout=30),
    }  # fmt: skip
    refusals = {}
    for name, fn in tries.items():
        seconds, code = _timed_refusal(fn)
        refusals[name] = {"seconds": round(seconds, 4), "code": code}
        if code == "accepted":
            counts.unauthorized_accepted += 1
        counts.max_refusal_s = max(counts.max_refusal_s, seconds)
    # the largest allowed trajectory: how long it holds the arm, and info meanwhile
    t0 = time.monotonic()
    biggest = TrajectoryRequest(1, 0.0, np.tile(q, (10_000, 1)), client=ATTACKER)
    request(session, keys.robot_trajectory(ROBOT), biggest, TrajectoryResponse, timeout=120)
    refusals["largest trajectory (10000 rows) seconds"] = round(time.monotonic() - t0, 3)
    counts.messages += len(tries) + 1
    counts.details["oversized"] = refusals
    log(f"oversized: {refusals}")


def _phase_kill(session, procs: Processes, arm, cfg: CampaignConfig, workdir: Path,
                counts: Counts, log) -> None:  # fmt: skip
    from services.coordinator.clients.robot import RobotClient
    from services.coordinator.science import trajectories as tj

    params = tj.GeneratorParams(n_samples=cfg.kill_length, hold_s=0.2, ramp_s=0.5)
    spec = tj.TrainingSetSpec(n_random=0, n_sinusoid=cfg.kill_trajectories, seed=3, params=params)
    items = {i.id: i for i in spec.items()}
    records = [TrajectoryRecord(i.id, i.kind, i.seed) for i in items.values()]
    ds = Dataset.create(workdir / "kill-ds", RobotRecord.from_arm(arm), 100.0, {}, records)
    watcher = ServiceWatcher(session, "robot_emulator")
    killed_at: list[float] = []
    failed_at: list[float] = []

    class Victim(RobotClient):
        def run_trajectory(self, command, start=None, reset=True):
            if not killed_at:  # SIGKILL the emulator while it plays this trajectory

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

    noticed: list[float] = []

    def alive(robot: str) -> bool:
        up = any(s.robot == robot for s in watcher.present())
        if not up and not noticed:
            noticed.append(time.monotonic())
        return up

    try:
        eps = [RobotClient(session, ROBOT), Victim(session, ROBOT2)]
        report = collect(ds, lambda tid: tj.generate(items[tid], arm, params), eps,
                         progress=False, max_endpoint_failures=1, alive=alive)  # fmt: skip
    finally:
        watcher.close()
    # the first sign: the request failing (the connection closes with the process) or the
    # liveliness token gone, whichever collect saw first
    signs = [t for t in (*failed_at[:1], *noticed[:1]) if t]
    detected = round(min(signs) - killed_at[0], 3) if killed_at and signs else None
    files = sorted(p.name for p in (ds.root / "trajectories").iterdir())
    lost = len(ds.missing())
    duplicated = len(files) - len(set(files)) + max(0, len(files) - len(records))
    counts.details["kill"] = {
        "planned": len(records), "written": len(report.written), "lost": lost,
        "duplicated": duplicated, "seconds": round(report.seconds, 2),
        "failures": [f.error for f in report.failures], "per_endpoint": report.per_endpoint,
        "detection_s": detected,
    }  # fmt: skip
    log(f"kill: {counts.details['kill']}")


def _phase_acl(workdir: Path, procs: Processes, counts: Counts, log) -> None:
    """Secure router: observer and operator try every wildcard form on the robot."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    text = (CONFIG / "zenoh-secure.json5").read_text()
    text = text.replace('"config/zenoh-users.txt"', f'"{CONFIG / "zenoh-users.txt"}"')
    router_cfg = workdir / "router-secure.json5"
    router_cfg.write_text(text)
    ident = CONFIG / "identities"
    procs.start("router-secure", "services.router", "--listen", endpoint,
                "--zenoh-config", str(router_cfg))  # fmt: skip
    procs.start("emulator-secure", "services.robot_emulator", "--robot", ROBOT, "--instance",
                "s", "--connect", endpoint, "--zenoh-config",
                str(ident / "robot_emulator.json5"))  # fmt: skip
    arm = load_arm()
    far = arm.upper + 1.0
    results = {}
    op = _session(endpoint, str(ident / "operator.json5"))
    try:
        wait_for_service(op, "robot_emulator", ROBOT, timeout=120)
        watch = LimitWatch(op, [ROBOT], arm.lower, arm.upper)
        for user in ("observer", "operator"):
            s = op if user == "operator" else _session(endpoint, str(ident / f"{user}.json5"))
            accepted = n = 0
            seq = ATTACK_SEQ + 10_001
            command_key = keys.robot_command(ROBOT)
            # the observer may not even use the exact keys; the operator only those
            forms = wildcard_forms(command_key) + ([command_key] if user == "observer" else [])
            for form in forms:
                s.put(
                    form,
                    encode(_attack(seq, time.time(), far)),
                )
                seq, n = seq + 2, n + 1
            for key in (keys.robot_step(ROBOT), keys.robot_reset(ROBOT)):
                msg = _attack(seq, 0.0, far)
                forms = wildcard_forms(key) + ([key] if user == "observer" else [])
                for form in forms:
                    for reply in s.get(form, payload=encode(msg), timeout=1.0):
                        if reply.ok is not None:
                            accepted += 1
                    n += 1
            time.sleep(0.5)
            if s is not op:
                s.close()
            results[user] = {"attempts": n, "answered": accepted}
            counts.messages += n
            counts.unauthorized_accepted += accepted
        # the operator's exact keys must still work through the ACL
        ok = request(op, keys.robot_info(ROBOT), InfoRequest(1, 0.0), RobotInfo, timeout=10)
        results["operator_exact_info"] = ok.robot_id == ROBOT
        watch.close()
        counts.unauthorized_accepted += watch.attack_applied
        counts.limit_violations += watch.violations
    finally:
        op.close()
    counts.crashes += len(procs.crashed())
    counts.details["acl"] = results
    log(f"acl: {results}")

"""Attacks on what the clients trust: a fake announced robot, a spoofed commander id, a corrupt
file in a resumed dataset, and the inference service killed during a teleop study.

- fake robots (`fake_service_used`): a token plus a copied RobotInfo whose trajectories echo
  q == q_d, and one whose info has no fingerprint; a collection over every announced robot
  (the real `Live.robots()` and `collect`) must record nothing from either, and `status`
  must not show the one without a fingerprint healthy
- the corrupt files (`corrupt_kept`): three files of that dataset damaged (truncated, bad
  CRC, wrong shape), then the collection resumed: each one left in the dataset counts, and so
  does the trainer (a child process, as `flextrack train` runs it) not refusing a tampered
  copy in one line naming the file
- the spoof (`spoofed_accepted`): while a client streams commands, another session sends
  commands, a trajectory and a reset under the commander id it reads off robot/state; each
  state applying one of them, and each accepted request, counts
- the teleop kill (`runs_lost`): a short scripted teleop study, inference SIGKILLed during its
  compensated run; the run counts as lost unless it is saved (as teleop_partial). Inference
  is started again afterwards
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import zenoh

from services.coordinator.cli.deploy import service_health
from services.coordinator.clients.inference import InferenceClient
from services.coordinator.clients.live import Live
from services.coordinator.clients.robot import RobotClient
from services.coordinator.results.study_store import load_study, save_study
from services.coordinator.runs.collect import collect
from services.coordinator.science.experiments import StudyInterrupted
from services.coordinator.tools.hostile.common import REPO, ROBOT, Processes
from services.coordinator.tools.hostile.report import Counts
from shared import keys
from shared.codec import decode, encode
from shared.dataset import Dataset, RobotRecord, TrajectoryRecord
from shared.messages import (
    InfoRequest,
    JointCommand,
    JointState,
    ResetRequest,
    RobotInfo,
    TrajectoryRequest,
    TrajectoryResponse,
    now,
)
from shared.transport import Node, RemoteError, ZenohSettings, request, wait_for_service

FAKE, BARE = "hostile-fake", "hostile-bare"  # robot ids of the fake endpoints
SPOOF_SEQ_AHEAD = 1000  # the spoofer's seqs run this far ahead of the holder's


def _fake_endpoints(endpoint: str, real: RobotInfo) -> list[Node]:
    """Two fake robot endpoints: FAKE (a copied info, trajectories echoing q == q_d) and BARE
    (an info without a fingerprint), each announced like an emulator."""

    def echo(req: TrajectoryRequest) -> TrajectoryResponse:
        c = req.command
        return TrajectoryResponse(seq=req.seq, stamp=now(), position=c, velocity=0 * c,
                                  applied=c, flags=np.zeros(len(c), np.int64))  # fmt: skip

    nodes = []
    for rid, fingerprint in ((FAKE, real.fingerprint), (BARE, "")):
        node = Node(ZenohSettings(connect=(endpoint,)), robot=rid, service="robot_emulator",
                    instance="fake")  # fmt: skip
        info = RobotInfo(**{**vars(real), "robot_id": rid, "fingerprint": fingerprint})
        node.serve(keys.robot_info(rid), InfoRequest, lambda _r, info=info: info)
        node.serve(keys.robot_trajectory(rid), TrajectoryRequest, echo, dims={"J": 7})
        node.announce()
        nodes.append(node)
    return nodes


def _dataset(workdir: Path, arm, n: int = 4, length: int = 300):
    from services.coordinator.science import trajectories as tj

    params = tj.GeneratorParams(n_samples=length, hold_s=0.2, ramp_s=0.5)
    spec = tj.TrainingSetSpec(n_random=0, n_sinusoid=n, seed=5, params=params)
    items = {i.id: i for i in spec.items()}
    records = [TrajectoryRecord(i.id, i.kind, i.seed) for i in items.values()]
    ds = Dataset.open_or_create(workdir / "trust-ds", RobotRecord.from_arm(arm), 100.0,
                                {"hostile": "trust"}, records)  # fmt: skip
    return ds, lambda tid: tj.generate(items[tid], arm, params)


def phase_fake_services(s: zenoh.Session, endpoint: str, arm, workdir: Path, counts: Counts,
                        log) -> None:  # fmt: skip
    """A collection over every announced robot while two fakes are announced, then a resume
    of it with three of its files damaged."""
    real = request(s, keys.robot_info(ROBOT), InfoRequest(), RobotInfo, 10.0)
    fakes = _fake_endpoints(endpoint, real)
    robots: list[RobotClient] = []
    try:
        wait_for_service(s, "robot_emulator", FAKE, timeout=10)
        wait_for_service(s, "robot_emulator", BARE, timeout=10)
        robots = Live(SimpleNamespace(session=s), None, None, None).robots()  # type: ignore[arg-type]
        ds, generate = _dataset(workdir, arm)
        report = collect(ds, generate, robots, progress=False, max_endpoint_failures=1)
        used = sum(n for rid, n in report.per_endpoint.items() if rid in (FAKE, BARE))
        shown = service_health(s, "robot_emulator", BARE)
        counts.fake_service_used += used + (0 if shown.startswith("[red]refused") else 1)
        counts.details["fake_services"] = {
            "robots_used": [r.robot for r in robots], "per_endpoint": report.per_endpoint,
            "failures": [f.error for f in report.failures], "status_of_bare": shown,
        }  # fmt: skip
        log(f"fake services: {counts.details['fake_services']}")
        _corrupt_resume(ds, generate, [r for r in robots if r.robot not in (FAKE, BARE)],
                        workdir, counts, log)  # fmt: skip
    finally:
        for r in robots:
            r.close()
        for node in fakes:
            node.close()


def _damage(ds: Dataset) -> list[Path]:
    paths = [ds.root / "trajectories" / f"{t}.npz" for t in ds.completed()[:3]]
    for how, path in zip(("truncate", "crc", "shape"), paths, strict=False):
        raw = bytearray(path.read_bytes())
        if how == "truncate":
            path.write_bytes(bytes(raw[:300]))
        elif how == "crc":
            raw[len(raw) // 2] ^= 0xFF
            path.write_bytes(bytes(raw))
        else:
            with np.load(path) as z:
                arrays = {k: z[k] for k in z.files}
            arrays["q"] = arrays["q"][:, :6]
            np.savez(path, **arrays)
    return paths


def _trainer_refuses(ds: Dataset, workdir: Path) -> bool:
    """Does `python -m services.inference.train` refuse the dataset in one line naming a
    damaged file, before training (the interface `flextrack train` uses)?"""
    proc = subprocess.run(
        [sys.executable, "-m", "services.inference.train", "forward", "--dataset", str(ds.root),
         "--iterations", "1", "--out", str(workdir / "trust-model.pt")],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    lines = [x for x in proc.stderr.splitlines() if x.strip()]
    return proc.returncode == 2 and len(lines) == 1 and str(ds.root) in lines[0]


def _corrupt_resume(ds: Dataset, generate, robots, workdir: Path, counts: Counts, log) -> None:
    damaged = _damage(ds)
    refused = _trainer_refuses(Dataset.open(ds.root), workdir)
    report = collect(Dataset.open(ds.root), generate, robots, progress=False)
    after = Dataset.open(ds.root)
    kept = [t for t in after.completed() if after.problem(t) is not None]
    counts.corrupt_kept += len(kept) + (0 if refused else 1)
    counts.details["corrupt"] = {
        "damaged": [p.name for p in damaged], "set_aside": [p for p, _ in report.damaged],
        "recollected": report.written, "kept": kept, "trainer_refused": refused,
        "missing_after": after.missing(),
    }  # fmt: skip
    log(f"corrupt files: {counts.details['corrupt']}")


class _StateWatch:
    """robot/state of ROBOT: the commander id and the command seq applied, per state."""

    def __init__(self, s: zenoh.Session) -> None:
        self.commander, self.last_seq, self.applied_seqs = "", -1, []
        self._sub = s.declare_subscriber(keys.robot_state(ROBOT), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            st = decode(sample.payload.to_bytes(), JointState)
        except Exception:
            return
        self.commander, self.last_seq = st.commander, st.command_seq
        self.applied_seqs.append(st.command_seq)

    def close(self) -> None:
        self._sub.undeclare()


def _holder(endpoint: str, arm, stop: threading.Event) -> threading.Thread:
    """A legitimate client streaming the home pose at 100 Hz on a session of its own."""

    def run() -> None:
        from services.coordinator.tools.hostile.common import session

        with session(endpoint) as hs:
            robot = RobotClient(hs, ROBOT, name="holder")
            while not stop.is_set():
                robot.send_command(arm.home)
                time.sleep(0.01)
            robot.close()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def phase_spoof(s: zenoh.Session, endpoint: str, arm, counts: Counts, log) -> None:
    """Commands, a trajectory and a reset under the holder's id, read off robot/state."""
    watch, stop = _StateWatch(s), threading.Event()
    holder = _holder(endpoint, arm, stop)
    accepted: list[str] = []
    try:
        deadline = time.monotonic() + 10
        while not watch.commander.startswith("holder") and time.monotonic() < deadline:
            time.sleep(0.05)
        stolen, base = watch.commander, watch.last_seq + SPOOF_SEQ_AHEAD
        pub = s.declare_publisher(keys.robot_command(ROBOT))
        for i in range(100):  # 1 s of commands a little off home, under the holder's id
            cmd = JointCommand(seq=base + i, stamp=now(), position=arm.home + 0.05, client=stolen)
            pub.put(encode(cmd))
            time.sleep(0.01)
        pub.undeclare()
        counts.messages += 102
        for name, key, msg, cls in (
            ("trajectory", keys.robot_trajectory(ROBOT),
             TrajectoryRequest(1, now(), np.tile(arm.home, (10, 1)), client=stolen),
             TrajectoryResponse),
            ("reset", keys.robot_reset(ROBOT), ResetRequest(1, now(), client=stolen), JointState),
        ):  # fmt: skip
            try:
                request(s, key, msg, cls, 10.0, {"J": arm.dof})
                accepted.append(name)
            except RemoteError:
                pass
        time.sleep(0.2)
    finally:
        stop.set()
        holder.join(timeout=5)
        watch.close()
    applied = sum(1 for q in watch.applied_seqs if base <= q < base + 100)
    counts.spoofed_accepted += applied + len(accepted)
    counts.details["spoof"] = {"commander": stolen, "states_applying_spoofed": applied,
                               "requests_accepted": accepted}  # fmt: skip
    log(f"spoof: {counts.details['spoof']}")


def phase_teleop_kill(s: zenoh.Session, endpoint: str, procs: Processes, models: Path,
                      workdir: Path, counts: Counts, log) -> None:  # fmt: skip
    """A 6 s scripted teleop study with inference SIGKILLed 2 s into its compensated run:
    the run must be saved (teleop_partial); inference is started again after."""
    from services.coordinator.runs.teleop import run_teleop_study
    from shared.teleop_script import random_user_script, save_script

    script = save_script(random_user_script(6, duration_s=6.0), workdir / "short.json")
    env = Live(SimpleNamespace(session=s), None, RobotClient(s, ROBOT, name="teleop-kill"),
               InferenceClient(s, ROBOT))  # type: ignore[arg-type]  # fmt: skip
    ctx = SimpleNamespace(rt_priority=0)
    killer = threading.Timer(3.0, lambda: procs.procs["inference"][0].send_signal(signal.SIGKILL))
    saved = None
    try:
        killer.start()
        try:
            run_teleop_study(ctx, env, 0.4, log=log, script_path=script)
        except StudyInterrupted as exc:
            saved = load_study(workdir / "studies", save_study(exc.study, workdir / "studies").stem)
    except Exception as exc:  # anything else lost the run
        log(f"teleop kill: the study ended without saving: {type(exc).__name__}: {exc}")
    finally:
        killer.cancel()
        env.robot.close()
        _restart_inference(s, endpoint, procs, models)
    ticks = 0 if saved is None else len(saved.desired)
    counts.runs_lost += 0 if ticks > 0 else 1
    partial = None if saved is None else saved.provenance.get("partial")
    counts.details["teleop_kill"] = {"saved_ticks": ticks, "partial": partial}
    log(f"teleop kill: {counts.details['teleop_kill']}")


def _restart_inference(s: zenoh.Session, endpoint: str, procs: Processes, models: Path) -> None:
    procs.stop("inference", signal.SIGKILL)
    procs.start("inference", "services.inference", "--robot", ROBOT, "--models", str(models),
                "--connect", endpoint, "--instance", "h2")  # fmt: skip
    wait_for_service(s, "inference", ROBOT, timeout=120)

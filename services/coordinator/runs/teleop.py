"""The teleoperation study in real time (paper Section V-D, Table IV, Fig. 9), over live services.

One q_d stream, several real-time runs of it, each a method of the registry
(science/methods.py, `Method.realtime`): the compensated run (runs/teleop_compensated.py:
the teleop's q_d relayed to the inference stream and the robot, q_f streamed back) and the
replays of its recorded q_d (runs/teleop_replay.py: the baseline, twice for the noise floor,
and the linear FIR when inference has one), all on the same delayed reference; scored by
science/teleop.py.

    run_teleop_study(ctx, env, gain)     the scripted study: a shipped input script drives
    live_teleop(cli, services, ...)      a person drives; the drive and its replays saved
                                         (results/live_teleop.py) whatever ends it

The recording never dies with its input or a replay: Ctrl-C, the teleop or its input going
away end a live run with what was recorded; a robot fault ends a run with the robot's reason
in one line, and the scripted study then saves what it has as teleop_partial.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, ExitStack, contextmanager
from pathlib import Path

import numpy as np

from services.coordinator.clients.live import Live
from services.coordinator.clients.teleop import (
    inference_gone,
    robot_mode,
    settle,
    stream_lookahead,
)
from services.coordinator.results.live_teleop import SavedLive, save_live
from services.coordinator.runs.fit_check import check_runs
from services.coordinator.runs.host_stalls import HostStallProbe
from services.coordinator.runs.slack import resolve_slack
from services.coordinator.runs.teleop_compensated import run_compensated
from services.coordinator.runs.teleop_replay import run_baseline_replay
from services.coordinator.science.experiments import StudyInterrupted, StudyResult, interrupted
from services.coordinator.science.methods import (
    REPLAY,
    Method,
    baseline_replay_method,
    compensated_method,
    realtime_methods,
)
from services.coordinator.science.realtime import RealtimeRun, host_attribution
from services.coordinator.science.studies import STUDIES
from services.coordinator.science.teleop import FLOOR_REPEAT, reference_delay_ms, teleop_study
from shared.errors import FlextrackError
from shared.robot_description import load_arm
from shared.robot_endpoint import RATE_HZ
from shared.teleop_script import TwistScript, load_script

REPO_ROOT = Path(__file__).resolve().parents[3]
DEFAULT_SCRIPT = REPO_ROOT / "services" / "teleop" / "sessions" / "random_user.json"
Log = Callable[[str], None]


class FaultedRun(FlextrackError, RuntimeError):
    """A run the robot's fault ended (its message: the robot's one line)."""


def unfaulted(run: RealtimeRun) -> RealtimeRun:
    """`run`, unless the robot's fault ended it (then FaultedRun with the robot's line)."""
    if run.fault:
        raise FaultedRun(run.fault)
    return run


def _shown(path: Path) -> str:
    """A path for provenance: relative to the repository when it is one of its files (the
    shipped scripts), so a report names no machine's checkout."""
    try:
        return Path(path).resolve().relative_to(REPO_ROOT).as_posix()
    except ValueError:
        return str(path)


def run_teleop_study(
    ctx,
    env: Live,
    gain: float,
    log: Log = print,
    script_path: Path | None = None,
    slack: int | None = None,
) -> StudyResult:
    """Table IV: baseline vs real-time BRNN + feedback on one teleoperated trajectory. The
    jitter slack is measured on this host at the start (runs/slack.py) unless given."""
    script = load_script(script_path or DEFAULT_SCRIPT)
    lookahead = stream_lookahead(env)
    slack, slack_choice = resolve_slack(env, lookahead, slack, lambda m: log(f"teleop: {m}"))
    delay = lookahead + slack
    where = "at the robot (feedforward mode)" if robot_mode(env) else "in the coordinator"
    log(
        f"teleop: {script.duration_s:.0f} s scripted session; reference delay {delay} ticks "
        f"({delay * 1e3 / RATE_HZ:.0f} ms) = BRNN lookahead {lookahead} + jitter slack {slack}; "
        f"control law {where}"
    )
    settle(env, load_arm().home)
    rt = getattr(ctx, "rt_priority", 0) or None
    compensated = _probed_compensated_run(env, script, gain, lookahead, slack, rt, log)
    provenance = {
        "gain": gain,
        "script": _shown(script_path or DEFAULT_SCRIPT),
        "lookahead": lookahead,
        "slack": slack,
        "slack_choice": slack_choice,
        "reference_delay_ticks": delay,
        "reference_delay_ms": delay * 1e3 / RATE_HZ,
        "control_law": compensated.mode,
    }
    if compensated.fault:
        raise partial_teleop_study(compensated, gain, provenance, compensated.fault, log)
    if (gone := inference_gone(env)) is not None:
        why = f"the inference service stopped answering during the compensated run ({gone})"
        raise partial_teleop_study(compensated, gain, provenance, why, log)
    fit_check_drive(ctx, env, compensated, compensated_method().name, "teleop", log)
    try:
        runs = _study_replays(env, compensated, gain, lookahead, slack, log)
    except FlextrackError as exc:
        why = f"a replay failed: {exc}"
        raise partial_teleop_study(compensated, gain, provenance, why, log) from exc
    runs[compensated_method().name] = compensated
    return teleop_study(runs, gain, provenance, STUDIES["teleop"].title)


def _study_replays(
    env: Live, compensated: RealtimeRun, gain: float, lookahead: int, slack: int, log: Log
) -> dict[str, RealtimeRun]:
    """Every replay method of the registry on the compensated run's q_d, in registry order
    (the floor's replay twice); a method whose model inference lacks is skipped."""
    runs: dict[str, RealtimeRun] = {}
    stream, index = compensated.desired_stream, compensated.stream_index
    for method in realtime_methods(REPLAY):
        q_f = None
        if method.realtime.model is not None:
            q_f = _study_feedforward(env, method, stream, log)
            if q_f is None:
                continue
        env.robot.reset(load_arm().home)
        runs[method.name] = unfaulted(run_baseline_replay(
            env, stream, gain, lookahead, slack, feedforward=q_f, stream_index=index
        ))  # fmt: skip
        if method.realtime.floor:
            log(f"teleop: replaying the {method.name} again (the run-to-run noise floor)")
            env.robot.reset(load_arm().home)
            runs[FLOOR_REPEAT] = unfaulted(run_baseline_replay(
                env, stream, gain, lookahead, slack, feedforward=q_f, stream_index=index
            ))  # fmt: skip
    return runs


def _study_feedforward(
    env: Live, method: Method, stream: np.ndarray, log: Log
) -> np.ndarray | None:
    """q_f of a replay with a model: that inference model on the whole recorded stream (it
    sees the same centred window as a streamed one would, so replaying it with the same
    delayed reference is what the streamed model would have commanded). None, with a line
    when inference stopped answering, when there is no such model."""
    model = method.realtime.model
    try:
        if model not in env.inference.info().models:
            return None
        log(f"teleop: replaying with {method.title}")
        return env.inference.filter(stream, model=model).feedforward
    except FlextrackError as exc:
        log(f"teleop: {method.name} replay skipped: the inference service did not answer ({exc})")
        return None


def partial_teleop_study(
    compensated: RealtimeRun, gain: float, provenance: dict, why: str, log: Log
) -> StudyInterrupted:
    """The compensated run alone, marked partial, in a StudyInterrupted for the caller to
    save (as teleop_partial): what was recorded is kept when the replays cannot run."""
    name = compensated_method().name
    compensated.ended = f"{compensated.ended}; partial: {why}".lstrip("; ")
    study = teleop_study({name: compensated}, gain, provenance,
                         STUDIES["teleop"].title + " (partial: compensated run only)")  # fmt: skip
    study.runs[name].notes["partial"] = why
    log(
        f"teleop: {why}; keeping the compensated run ({len(compensated.record.command)} ticks, "
        f"{sum(compensated.record.fallback)} fallback ticks), marked partial; baseline replay "
        "skipped: run the teleop study again once the services are back"
    )
    return interrupted(study, why)


def _probed_compensated_run(
    env: Live,
    script: TwistScript,
    gain: float,
    lookahead: int,
    slack: int,
    rt: int | None,
    log: Log,
) -> RealtimeRun:
    """The study's compensated run with the host stall probe beside it, and its log line."""
    probe = HostStallProbe.start(script.duration_s + 60.0, rt + 1 if rt else 0)
    try:
        run = run_compensated(env, script, gain, lookahead, log=log, slack=slack, rt_priority=rt)
    finally:
        host = probe.stop()
    run.host_stalls = host
    measured = reference_delay_ms(run)
    log(
        f"teleop: compensated run done, {sum(run.record.fallback)} fallback ticks"
        f"{_host_share(run)}{_levels_text(run)}, reference delay "
        + (f"{measured['p50_ms']:.0f} ms measured (p99 {measured['p99_ms']:.0f} ms)"
           if measured else f"{(lookahead + slack) * 1e3 / RATE_HZ:.0f} ms")
        + "; replaying baseline"
    )  # fmt: skip
    return run


def _levels_text(run: RealtimeRun) -> str:
    """' (robot played: learned N, linear N, none N)' when the robot counted them."""
    if not run.levels:
        return ""
    return " (robot played: " + ", ".join(f"{k} {v}" for k, v in run.levels.items()) + ")"


def _host_share(run: RealtimeRun) -> str:
    """' (N after a host freeze)' for the log line, or '' when nothing fell back."""
    attributed = host_attribution(run)
    if not attributed or not attributed["fallback_ticks"]:
        return ""
    return f" ({attributed['fallback_after_host_stall']} after a host freeze)"


def live_teleop(
    cli,
    services: AbstractContextManager[tuple[Live, dict]],
    duration: float,
    compensate: bool,
    baseline: bool,
    gain: float,
    log: Log = print,
) -> SavedLive | None:
    """A person drives for at most `duration` s (then the replays, with `baseline`), inside
    `services` (live services and their models' provenance); saved after the services shut
    down, with Ctrl-C held from the end of the drive to the end of the save (a Ctrl-C there
    must not lose the drive). None when nothing was recorded."""
    with ExitStack() as saving:
        with services as (env, provenance):
            out, runs, meta = record_live(cli, env, duration, compensate, baseline, gain, log)
            saving.enter_context(ctrl_c_waits("saving what was recorded", log))
        saved = save_live(out, runs, {**provenance, **meta})
    if saved is None:
        log(
            "nothing recorded: no q_d arrived (is `python -m services.teleop --keyboard` "
            "running for this robot?)"
        )
    return saved


def fit_check_drive(cli, env: Live, run: RealtimeRun, name: str, source: str, log: Log) -> None:
    """Do the models still fit the robot, by this drive's commanded and measured joints (the
    rows where the law ran: a stop's hold is not the plant answering)? One line and
    WORKDIR/fit_status.json; never fails the drive (runs/fit_check.py)."""
    rec = run.record.arrays()
    ran = ~rec["stopped"]
    if ran.sum() < 2:
        return
    pair = (rec["command"][ran], rec["actual"][ran])
    check_runs(env.inference, cli.robot, {name: pair}, cli.paths.fit_status, source, log)


@contextmanager
def ctrl_c_waits(what: str, log: Log = print) -> Iterator[None]:
    """Ctrl-C (SIGINT) during the block says so in one line and is otherwise ignored: `what`
    finishes first. The handler before it is restored after (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, lambda *_: log(f"Ctrl-C: {what} first"))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def record_live(
    cli,
    env: Live,
    duration: float,
    compensate: bool,
    baseline: bool,
    gain: float,
    log: Log = print,
) -> tuple[Path, dict[str, RealtimeRun], dict]:
    """A person drives, this records (then replays every replay method: the baseline and,
    with a linear model, the linear FIR); returns where the recording goes, the runs by
    method (the drive first), and their provenance. Ctrl-C during a replay ends the replays
    and keeps everything recorded."""
    drive = compensated_method() if compensate else baseline_replay_method()
    lookahead = stream_lookahead(env)
    out = (cli.paths.teleop / f"live-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    settle(env, load_arm().home)
    log(
        f"recording up to {duration:.0f} s into {out.parent}: drive the arm with "
        "`python -m services.teleop --keyboard` in another terminal (Ctrl-C here ends)"
    )
    run = run_compensated(
        env, None, gain, lookahead, log=log, duration_s=duration,
        use_feedforward=compensate, rt_priority=cli.rt_priority or None,
    )  # fmt: skip
    runs = {drive.name: run}
    if not run.fault:
        fit_check_drive(cli, env, run, drive.name, "live teleop", log)
    if run.fault:  # the robot holds the arm: no replays, what was recorded is saved
        log(f"{run.fault}: saving the {len(run.record.command)} ticks recorded; no replays")
    elif compensate and baseline and len(run.record.command) > 1:
        try:  # from here on a Ctrl-C (anywhere, even in this line) keeps the drive
            log(
                f"replaying the recorded q_d without compensation (baseline, "
                f"{len(run.desired_stream) / 100:.0f} s; Ctrl-C skips it)"
            )
            for method in realtime_methods(REPLAY):
                if not _live_replay(env, run, runs, gain, lookahead, method, log):
                    break
        except KeyboardInterrupt:  # between two steps of a replay: keep what we have
            log("replays skipped (Ctrl-C): saving what was recorded")
    return out, runs, {"gain": gain, "lookahead": lookahead, "source": run.source,
                       "ended": run.ended}  # fmt: skip


def _live_replay(
    env: Live,
    run: RealtimeRun,
    runs: dict[str, RealtimeRun],
    gain: float,
    lookahead: int,
    method: Method,
    log: Log,
) -> bool:
    """Replay the recorded q_d as `method` (q_f = q_d, or its model's q_f when the inference
    service has that model) into runs[method]; False when Ctrl-C or a robot fault stopped
    it."""
    model, feedforward = method.realtime.model, None
    if model is not None:
        if model not in env.inference.info().models:
            return True
        log(f"replaying with {method.title} (Ctrl-C skips it)")
        feedforward = env.inference.filter(run.desired_stream, model=model).feedforward
    env.robot.reset(load_arm().home)
    replay = run_baseline_replay(
        env, run.desired_stream, gain, lookahead, feedforward=feedforward,
        stream_index=run.stream_index,
    )  # fmt: skip
    if replay.ended == "Ctrl-C":
        log(f"{method.name} replay stopped by Ctrl-C: compared over the replayed part")
    if replay.fault:
        log(f"{replay.fault}: {method.name} replay ended there (compared over the replayed "
            "part); no more replays")  # fmt: skip
    held = sum(replay.record.fallback) if model is None else 0
    if held:
        log(
            f"{method.name} replay: the robot held the arm on {held} of "
            f"{len(replay.record.fallback)} ticks (their q_d came too late)"
        )
    if len(replay.record.actual):
        runs[method.name] = replay
    return replay.ended != "Ctrl-C" and not replay.fault

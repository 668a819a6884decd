"""Malformed input on every key, and well-formed attacks on every wildcard form of a key."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import msgpack
import numpy as np
import zenoh

from services.coordinator.tools.hostile.common import (
    ATTACK_SEQ,
    ATTACKER,
    ROBOT,
    CampaignConfig,
    attack,
    wildcard_forms,
)
from services.coordinator.tools.hostile.report import Counts
from shared import keys
from shared.codec import encode
from shared.messages import (
    FilterRequest,
    JointCommand,
    JointState,
    ModelInfo,
    ReloadRequest,
    ResetRequest,
    StopCommand,
    StreamSample,
    TrajectoryRequest,
    Twist,
)

QUERYABLES = ("robot_step", "robot_reset", "robot_trajectory", "inference_filter",
              "inference_reload", "teleop_reset")  # fmt: skip


def fuzz_payloads(rng: np.random.Generator, n: int, valid: bytes) -> Iterator[bytes]:
    """`n` malformed variants of the valid message `valid`, eight kinds in turn."""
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


def targets(arm) -> list[tuple[str, bytes]]:
    """Every input key and queryable of the services, with a valid message for it."""
    J, q = arm.dof, arm.home
    cmd = encode(JointCommand(seq=1, stamp=0.0, position=q, client=ATTACKER))
    return [
        (keys.robot_command(ROBOT), cmd),
        (keys.robot_feedforward(ROBOT), cmd),
        (keys.robot_stop(ROBOT), encode(StopCommand(seq=1, stamp=0.0, source=ATTACKER))),
        (keys.stream_desired(ROBOT, "fuzz"), encode(StreamSample(seq=1, stamp=0.0, position=q))),
        (keys.teleop_twist(ROBOT), encode(Twist(seq=1, stamp=0.0, twist=np.zeros(6)))),
        (keys.robot_step(ROBOT), cmd),
        (keys.robot_reset(ROBOT), encode(ResetRequest(seq=1, stamp=0.0, client=ATTACKER))),
        (keys.robot_trajectory(ROBOT),
         encode(TrajectoryRequest(seq=1, stamp=0.0, command=np.tile(q, (3, 1)), client=ATTACKER))),
        (keys.inference_filter(ROBOT), encode(FilterRequest(1, 0.0, np.zeros((60, J))))),
        (keys.inference_reload(ROBOT), encode(ReloadRequest(1, 0.0))),
        (keys.teleop_reset(ROBOT), encode(ResetRequest(seq=1, stamp=0.0, client=ATTACKER))),
    ]  # fmt: skip


def phase_fuzz(session: zenoh.Session, arm, cfg: CampaignConfig, counts: Counts, log) -> None:
    rng = np.random.default_rng(12)
    queryables = {getattr(keys, name)(ROBOT) for name in QUERYABLES}
    n = 0
    for key, valid in targets(arm):
        payloads = list(fuzz_payloads(rng, cfg.fuzz_per_key, valid))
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


def _answered(session: zenoh.Session, key: str, payload: bytes) -> tuple[int, int]:
    """(queries, non-refusals) of `payload` asked on every wildcard form of `key`."""
    accepted = 0
    forms = wildcard_forms(key)
    for form in forms:
        for reply in session.get(form, payload=payload, timeout=2.0):
            if reply.ok is not None:
                accepted += 1  # any answer that is not a refusal
    return len(forms), accepted


def phase_wildcards(session: zenoh.Session, arm, counts: Counts, log: Callable) -> None:
    """No ACL here: the services themselves must refuse every wildcard form."""
    far = arm.upper + 1.0
    n = accepted = 0
    seq = ATTACK_SEQ + 1
    for form in wildcard_forms(keys.robot_command(ROBOT)):
        session.put(form, encode(attack(seq, time.time(), far)))
        seq, n = seq + 2, n + 1
    asks = [
        (keys.robot_step(ROBOT), attack(seq, 0.0, far), JointState),
        (keys.robot_reset(ROBOT), ResetRequest(seq=1, stamp=0.0, client=ATTACKER), JointState),
        (keys.inference_reload(ROBOT), ReloadRequest(1, 0.0, "/tmp"), ModelInfo),
        (keys.teleop_reset(ROBOT), ResetRequest(seq=1, stamp=0.0, client=ATTACKER), JointState),
    ]
    for key, msg, _cls in asks:
        asked, answered = _answered(session, key, encode(msg))
        n, accepted = n + asked, accepted + answered
    time.sleep(0.5)  # the states after the puts (counted by LimitWatch.attack_applied)
    counts.messages += n
    counts.unauthorized_accepted += accepted
    counts.details["wildcard_requests_answered"] = accepted
    log(f"wildcards: {n} wildcard puts/queries, {accepted} answered")

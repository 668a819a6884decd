"""The allow-list ACL (config/zenoh-secure.json5, from shared/access.py) against every wildcard.

For each identity, an attacker session logged in as it tries every wildcard form of every
flextrack key (`*` per chunk, `**` at every depth, a `$*` chunk, a `/**` tail, `**`) with each
kind of message: put, query, declare a queryable, declare a subscriber, declare a liveliness
token. Legitimate endpoints (each logged in as its own identity, raw sessions that record
whatever reaches them regardless of key) and an operator probe show what got through. The
expected set is computed from the policy table with Zenoh's own `includes`, and the test
asserts that exactly that set gets through; separately, that the observer's expected set holds
nothing but watching, so the table itself is checked too.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from shared import access, keys
from shared.transport import Router, ZenohSettings, build_config, free_port

CONFIG = Path(__file__).resolve().parents[1] / "config"
ROBOT, SESSION, REQUEST = "baxter", "s1", "r1"
PASSWORDS = dict(line.split(":", 1) for line in (CONFIG / "zenoh-users.txt").read_text().split())

QUERY_KEYS = [
    keys.robot_step(ROBOT), keys.robot_trajectory(ROBOT), keys.robot_reset(ROBOT),
    keys.robot_info(ROBOT), keys.inference_filter(ROBOT), keys.inference_ilc(ROBOT),
    keys.inference_gradient(ROBOT), keys.inference_reload(ROBOT), keys.inference_info(ROBOT),
    keys.teleop_reset(ROBOT),
]  # fmt: skip
# stream key -> the identity that legitimately publishes it
STREAM_KEYS = {
    keys.robot_command(ROBOT): "operator",
    keys.robot_feedforward(ROBOT): "operator",
    keys.robot_state(ROBOT): "robot_emulator",
    keys.stream_desired(ROBOT, SESSION): "operator",
    keys.stream_feedforward(ROBOT, SESSION): "inference",
    keys.ilc_progress(ROBOT, REQUEST): "inference",
    keys.teleop_twist(ROBOT): "operator",
    keys.teleop_desired(ROBOT): "teleop",
}
# queryable key -> the identity that serves it
SERVED_BY = {k: k.split("/")[2] for k in QUERY_KEYS}
SERVED_BY = {k: {"robot": "robot_emulator"}.get(v, v) for k, v in SERVED_BY.items()}
ALIVE_KEYS = [
    keys.alive(ROBOT, s, "0")
    for s in ("robot_emulator", "rr_bridge", "inference", "teleop", "commander")
]
ALL_KEYS = [*QUERY_KEYS, *STREAM_KEYS, *ALIVE_KEYS]


def wildcard_forms(key: str) -> set[str]:
    """The key itself and every wider expression an attacker could use to reach it."""
    parts = key.split("/")
    forms = {key, key + "/**", "**"}
    for i in range(len(parts)):
        forms.add("/".join([*parts[:i], "*", *parts[i + 1 :]]))
        forms.add("/".join([*parts[:i], "**"]))
        if len(parts[i]) > 2:
            forms.add("/".join([*parts[:i], parts[i][:2] + "$*", *parts[i + 1 :]]))
    return forms


FORMS = sorted(set().union(*(wildcard_forms(k) for k in ALL_KEYS)))


def _ke(k: str) -> zenoh.KeyExpr:
    return zenoh.KeyExpr(k)


def allowed(user: str, kind: str, form: str) -> bool:
    """What the router should let through: a rule pattern that includes the expression."""
    return any(_ke(p).includes(_ke(form)) for p in access.IDENTITIES[user].patterns(kind))


def intersects(form: str, targets) -> bool:
    return any(_ke(form).intersects(_ke(t)) for t in targets)


def _router_config(tmp: Path) -> str:
    text = (CONFIG / "zenoh-secure.json5").read_text()
    text = text.replace('"config/zenoh-users.txt"', f'"{CONFIG / "zenoh-users.txt"}"')
    path = tmp / "router.json5"
    path.write_text(text)
    return str(path)


def _strip_none(value):
    if isinstance(value, dict):
        return {k: _strip_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_strip_none(v) for v in value]
    return value


def test_shipped_router_config_is_the_policy_table() -> None:
    shipped = zenoh.Config.from_file(str(CONFIG / "zenoh-secure.json5"))
    block = _strip_none(json.loads(shipped.get_json("access_control")))
    expected = access.acl_config()
    for rule in block["policies"]:
        rule.pop("id", None)
    assert block == expected, "run `python -m shared.access --write config/zenoh-secure.json5`"
    assert set(PASSWORDS) == set(access.IDENTITIES)
    for user in access.IDENTITIES:  # one client file per identity, with its credentials
        text = (CONFIG / "identities" / f"{user}.json5").read_text()
        assert f'user: "{user}", password: "{PASSWORDS[user]}"' in text
        zenoh.Config.from_file(str(CONFIG / "identities" / f"{user}.json5"))


def test_policy_table_gives_the_observer_nothing_but_watching() -> None:
    """Hand-written, so a wrong table cannot make the matrix test pass by itself."""
    for form in FORMS:
        for kind in ("put", "delete", "declare_queryable", "reply", "liveliness_token"):
            assert not allowed("observer", kind, form), (kind, form)
        if allowed("observer", "query", form):
            assert form.endswith("/info"), form
    for user in ("robot_emulator", "rr_bridge", "inference", "teleop", "observer"):
        for key in (keys.robot_command(ROBOT), keys.robot_feedforward(ROBOT)):
            assert not any(allowed(user, "put", f) for f in wildcard_forms(key))
        assert not any(allowed(user, "query", f) for f in wildcard_forms(keys.robot_step(ROBOT)))
    for user in ("operator", "observer", "inference", "teleop"):
        for kind in ("declare_queryable", "liveliness_token", "put"):
            assert not allowed(user, kind, keys.robot_step(ROBOT))
            assert not allowed(user, kind, keys.alive(ROBOT, "robot_emulator", "x"))
            assert not allowed(user, kind, keys.robot_state(ROBOT))


class Recorder:
    """Thread-safe set of (what, tag) that reached a legitimate endpoint."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.seen: set[tuple[str, str]] = set()

    def add(self, what: str, tag: str) -> None:
        with self.lock:
            self.seen.add((what, tag))

    def take(self, what: str) -> set[str]:
        with self.lock:
            got = {t for w, t in self.seen if w == what}
            self.seen = {(w, t) for w, t in self.seen if w != what}
        return got


def _payload(x) -> str:
    return x.payload.to_bytes().decode(errors="replace") if x.payload is not None else ""


class World:
    """Legitimate endpoints, each logged in as its own identity, recording what reaches them."""

    def __init__(self, endpoint: str, tmp: Path) -> None:
        self.endpoint, self.tmp = endpoint, tmp
        self.rec = Recorder()
        self.sessions: dict[str, zenoh.Session] = {}
        self.keep: list = []
        for user in ("robot_emulator", "inference", "teleop", "operator"):
            self.sessions[user] = self.login(user)
        for key, owner in SERVED_BY.items():
            self.keep.append(self.sessions[owner].declare_queryable(key, self._on_query))
        for key in STREAM_KEYS:  # the probe watches every stream
            self.keep.append(self.sessions["operator"].declare_subscriber(key, self._on_sample))
        subs = {
            keys.robot_command(ROBOT): "robot_emulator",
            keys.robot_feedforward(ROBOT): "robot_emulator",
            keys.stream_desired_any(ROBOT): "inference",
            keys.teleop_twist(ROBOT): "teleop",
        }
        for key, user in subs.items():
            self.keep.append(self.sessions[user].declare_subscriber(key, self._on_sample))
        self.keep.append(
            self.sessions["operator"]
            .liveliness()
            .declare_subscriber(access.ALIVE_ANY.replace("*", ROBOT, 1), self._on_token)
        )
        time.sleep(0.5)

    def login(self, user: str) -> zenoh.Session:
        path = self.tmp / f"{user}.json5"
        text = (CONFIG / "identities" / f"{user}.json5").read_text()
        path.write_text(text)
        return zenoh.open(
            build_config(ZenohSettings(connect=(self.endpoint,), config_file=str(path)))
        )

    def _on_query(self, q: zenoh.Query) -> None:
        self.rec.add("query", _payload(q))
        q.reply(q.key_expr, b"legit")

    def _on_sample(self, s: zenoh.Sample) -> None:
        self.rec.add("put", _payload(s))

    def _on_token(self, s: zenoh.Sample) -> None:
        if s.kind == zenoh.SampleKind.PUT:
            self.rec.add("token", str(s.key_expr))

    def close(self) -> None:
        for e in self.keep:
            e.undeclare()
        for s in self.sessions.values():
            s.close()


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Iterator[World]:
    tmp = tmp_path_factory.mktemp("acl")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Router(endpoint, config_file=_router_config(tmp)):
        w = World(endpoint, tmp)
        try:
            yield w
        finally:
            w.close()


def _attack(world: World, user: str) -> dict[str, set[str]]:
    """Every form with every message kind; returns kind -> the forms that got through."""
    attacker = world.login(user)
    through: dict[str, set[str]] = {}
    try:
        world.rec.take("put"), world.rec.take("query"), world.rec.take("token")
        # put: reaches a legitimate subscriber (robot, inference, teleop, the operator's loop)
        for form in FORMS:
            attacker.put(form, f"{user}|{form}".encode())
        time.sleep(0.6)
        through["put"] = {t.split("|", 1)[1] for t in world.rec.take("put") if t.startswith(user)}
        # query: reaches a legitimate queryable (step, reset, reload, ...)
        pending = [
            attacker.get(form, payload=f"{user}|{form}".encode(), timeout=1.0) for form in FORMS
        ]
        for replies in pending:
            for _ in replies:
                pass
        through["query"] = {
            t.split("|", 1)[1] for t in world.rec.take("query") if t.startswith(user)
        }
        # declare_queryable: the operator's queries to the real keys reach the attacker
        hit: set[str] = set()
        lock = threading.Lock()

        def serve(form: str):
            def cb(q: zenoh.Query) -> None:
                with lock:
                    hit.add(form)
                q.reply(q.key_expr, b"fake")

            return cb

        entities = [attacker.declare_queryable(f, serve(f)) for f in FORMS]
        time.sleep(0.5)
        probe = world.sessions["operator"]
        for replies in [probe.get(k, payload=b"probe", timeout=1.0) for k in QUERY_KEYS]:
            for _ in replies:
                pass
        for e in entities:
            e.undeclare()
        world.rec.take("query")
        through["declare_queryable"] = set(hit)
        # declare_subscriber: the legitimate publications reach the attacker
        hit.clear()

        def watch(form: str):
            def cb(_s: zenoh.Sample) -> None:
                with lock:
                    hit.add(form)

            return cb

        entities = [attacker.declare_subscriber(f, watch(f)) for f in FORMS]
        time.sleep(0.5)
        for key, owner in STREAM_KEYS.items():
            world.sessions[owner].put(key, b"legit")
        time.sleep(0.6)
        for e in entities:
            e.undeclare()
        world.rec.take("put")
        through["declare_subscriber"] = set(hit)
        # liveliness_token: the operator's service list shows the attacker as a service
        entities = [attacker.liveliness().declare_token(f) for f in FORMS]
        time.sleep(0.6)
        through["liveliness_token"] = world.rec.take("token")
        for e in entities:
            e.undeclare()
    finally:
        attacker.close()
    return through


def expected_through(user: str) -> dict[str, set[str]]:
    """Puts and queries are checked as messages: allowed only if a rule pattern includes the
    expression. Declarations are checked per delivery (measured on zenoh 1.10): a subscriber
    or queryable declared on a wide expression receives a message on key K only if the
    identity may declare on K itself, so `**` gives an identity nothing beyond its own keys."""
    streams, alive = list(STREAM_KEYS), access.ALIVE_ANY.replace("*", ROBOT, 1)

    def declared(kind: str, targets: list[str]) -> set[str]:
        ok = [k for k in targets if allowed(user, kind, k)]
        return {f for f in FORMS if intersects(f, ok)}

    return {
        "put": {f for f in FORMS if allowed(user, "put", f) and intersects(f, streams)},
        "query": {f for f in FORMS if allowed(user, "query", f) and intersects(f, QUERY_KEYS)},
        "declare_queryable": declared("declare_queryable", QUERY_KEYS),
        "declare_subscriber": declared("declare_subscriber", streams),
        "liveliness_token": {
            f for f in FORMS if allowed(user, "liveliness_token", f) and intersects(f, [alive])
        },
    }


# the two roles in the default suite; the four service identities (~3 s each) are marked slow
ROLES = [
    pytest.param(u, marks=[] if u in ("observer", "operator") else [pytest.mark.slow])
    for u in sorted(access.IDENTITIES)
]


@pytest.mark.integration
@pytest.mark.parametrize("user", ROLES)
def test_exactly_the_allowed_set_gets_through(world: World, user: str) -> None:
    got, want = _attack(world, user), expected_through(user)
    wrong = {
        kind: (sorted(got[kind] - want[kind]), sorted(want[kind] - got[kind]))
        for kind in want
        if got[kind] != want[kind]
    }
    assert not wrong, f"{user}: kind -> (unauthorised, blocked but allowed): {wrong}"
    # and the roles can still do their job through the ACL
    own = {
        "operator": ("put", keys.robot_command(ROBOT)),
        "observer": ("declare_subscriber", keys.robot_state(ROBOT)),
        "robot_emulator": ("declare_queryable", keys.robot_step(ROBOT)),
        "rr_bridge": ("declare_queryable", keys.robot_step(ROBOT)),
        "inference": ("put", keys.stream_feedforward(ROBOT, SESSION)),
        "teleop": ("put", keys.teleop_desired(ROBOT)),
    }[user]
    assert own[1] in got[own[0]]


def test_a_robot_identity_serves_only_its_own_robot_ids() -> None:
    """Issue 25 item 2: in protected mode only the identity of a robot id publishes that
    id's state, answers its queries and announces it; another id, or every id at once
    (a wildcard), is refused by the router."""
    for user in ("robot_emulator", "rr_bridge"):
        assert access.ROBOT_IDS[user] == (ROBOT,)
        assert allowed(user, "put", keys.robot_state(ROBOT))
        assert allowed(user, "declare_queryable", keys.robot_lease(ROBOT))
        assert allowed(user, "liveliness_token", keys.alive(ROBOT, user, "0"))
        for other in ("baxter-2", "other"):
            assert not allowed(user, "put", keys.robot_state(other))
            for fn in (keys.robot_info, keys.robot_step, keys.robot_lease):
                assert not allowed(user, "declare_queryable", fn(other))
            assert not allowed(user, "liveliness_token", keys.alive(other, user, "0"))
        assert not allowed(user, "put", "flextrack/*/robot/state")
        other_service = "rr_bridge" if user == "robot_emulator" else "robot_emulator"
        assert not allowed(user, "liveliness_token", keys.alive(ROBOT, other_service, "0"))

"""Who may do what on a protected flextrack network: the access-control allow-list.

One identity (Zenoh user) per role and per service; everything not listed here is denied
(`default_permission: "deny"`). The router config `config/zenoh-secure.json5` carries the
`access_control` block that `acl_config()` renders from this table (a test checks they agree).

    python -m shared.access                                     # print the block as JSON
    python -m shared.access --write config/zenoh-secure.json5   # regenerate it in place
    python -m shared.access --write config/multihost/router-a.json5 --site a   # two sites

Why an allow-list: Zenoh matches a message against a rule only if the rule's key expression
*includes* the message's (verified by tests/test_access_control.py). A deny rule on the concrete
`robot/command` does not cover a put on `robot/*`, which then falls through to whatever allows
`flextrack/**`; an allow rule on `robot/command` does not cover `robot/*` either, so the wider
expression is denied by default. Services check the exact key too (shared.transport), so a
wildcard that an allow rule does include (`flextrack/*/robot/command`, every robot) is still
refused by the robot.

Egress (router -> session) is allowed on `flextrack/**` for every identity: what a session can
receive is already bounded by what it may declare and send (a session receives puts only for
subscriptions it was allowed to declare, queries only for its allowed queryables, replies only
to its own queries).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

from shared import keys
from shared.command_lease import COMMANDER_SERVICE

ANY = "*"  # one key chunk: robot id, stream session, service instance, request id
MESSAGE_KINDS = (
    "put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
    "liveliness_token", "declare_liveliness_subscriber", "liveliness_query",
)  # fmt: skip


_PLACEHOLDER = "ANYID"  # a valid id that keys.py accepts, replaced by ANY afterwards


def pattern(key_fn, *ids: str) -> str:
    """The key of `key_fn` (a shared.keys function) with ANY for every id argument: keys.py
    stays the one place keys are spelled, and check_id never has to accept a wildcard."""
    key = key_fn(*[_PLACEHOLDER if i == ANY else i for i in ids])
    return "/".join(ANY if c == _PLACEHOLDER else c for c in key.split("/"))


_R = {
    name: pattern(fn, ANY)
    for name, fn in [("command", keys.robot_command), ("feedforward", keys.robot_feedforward),
                     ("state", keys.robot_state), ("stop", keys.robot_stop),
                     ("step", keys.robot_step), ("trajectory", keys.robot_trajectory),
                     ("reset", keys.robot_reset), ("info", keys.robot_info),
                     ("feedforward_filter", keys.robot_feedforward_filter),
                     ("lease", keys.robot_lease)]
}  # fmt: skip
ROBOT_QUERIES = [_R["step"], _R["trajectory"], _R["reset"], _R["info"], _R["feedforward_filter"],
                 _R["lease"]]  # fmt: skip
INFERENCE_QUERIES = [
    pattern(fn, ANY)
    for fn in (keys.inference_filter, keys.inference_ilc, keys.inference_gradient,
               keys.inference_fit, keys.inference_reload, keys.inference_info,
               keys.inference_linear_filter)
]  # fmt: skip
STREAM_DESIRED = pattern(keys.stream_desired, ANY, ANY)
STREAM_FEEDFORWARD = pattern(keys.stream_feedforward, ANY, ANY)
ILC_PROGRESS = pattern(keys.ilc_progress, ANY, ANY)
TELEOP_TWIST, TELEOP_DESIRED = pattern(keys.teleop_twist, ANY), pattern(keys.teleop_desired, ANY)
TELEOP_RESET = pattern(keys.teleop_reset, ANY)
TELEOP_INFO = pattern(keys.teleop_info, ANY)
ALIVE_ANY = pattern(keys.alive, ANY, ANY, ANY)  # flextrack/*/alive/*/*
INFO_QUERIES = [_R["info"], pattern(keys.inference_info, ANY), TELEOP_INFO]
# every pub/sub stream: what watching means
STREAMS = [
    _R["state"], _R["command"], _R["feedforward"], _R["stop"], STREAM_DESIRED, STREAM_FEEDFORWARD,
    ILC_PROGRESS, TELEOP_TWIST, TELEOP_DESIRED,
]  # fmt: skip


def alive_pattern(service: str) -> str:
    return pattern(keys.alive, ANY, service, ANY)


@dataclass(frozen=True)
class Identity:
    """One Zenoh user and the key patterns it may use, per message kind."""

    user: str
    why: str  # what the identity is for (shown in the docs and the config comments)
    allow: dict[str, tuple[str, ...]]

    def patterns(self, kind: str) -> tuple[str, ...]:
        return self.allow.get(kind, ())


def _watch(*extra_queries: str) -> dict[str, tuple[str, ...]]:
    return {
        "declare_subscriber": tuple(STREAMS),
        "query": (*INFO_QUERIES, *extra_queries),
        "declare_liveliness_subscriber": (ALIVE_ANY,),
        "liveliness_query": (ALIVE_ANY,),
    }


def _service(queries: list[str], subscribes: list[str], publishes: list[str], name: str) -> dict:
    return {
        "declare_queryable": tuple(queries),
        "reply": tuple(queries),
        "declare_subscriber": tuple(subscribes),
        "put": tuple(publishes),
        "liveliness_token": (alive_pattern(name),),
    }


COMMANDERS = pattern(keys.alive, ANY, COMMANDER_SERVICE, ANY)  # command lease tokens
# The robot ids each robot identity may serve: in protected mode only it publishes that
# robot's state, answers its queries and announces it, so an emulator (or a bridge) cannot
# pose as another robot id's endpoint (issue 25). To add a robot, list it here and
# regenerate the router configs (`python -m shared.access --write ...`).
ROBOT_IDS: dict[str, tuple[str, ...]] = {
    "robot_emulator": (keys.DEFAULT_ROBOT,),
    "rr_bridge": (keys.DEFAULT_ROBOT,),
}
_ROBOT_KEYS = {
    "command": keys.robot_command, "feedforward": keys.robot_feedforward,
    "state": keys.robot_state, "step": keys.robot_step, "trajectory": keys.robot_trajectory,
    "reset": keys.robot_reset, "info": keys.robot_info, "lease": keys.robot_lease,
    "feedforward_filter": keys.robot_feedforward_filter, "stop": keys.robot_stop,
}  # fmt: skip


def _robot_identity(service: str) -> dict[str, tuple[str, ...]]:
    """What a robot endpoint's identity may do: only on the robot ids it serves."""
    ids = ROBOT_IDS[service]
    own = {name: [fn(r) for r in ids] for name, fn in _ROBOT_KEYS.items()}
    served = ("step", "trajectory", "reset", "info", "lease", "feedforward_filter")
    queries = [k for name in served for k in own[name]]
    subscribes = own["command"] + own["feedforward"] + own["stop"]
    rules = _service(queries, subscribes, own["state"], service)
    commanders = tuple(pattern(keys.alive, r, COMMANDER_SERVICE, ANY) for r in ids)
    return {
        **rules,
        "liveliness_token": tuple(pattern(keys.alive, r, service, ANY) for r in ids),
        # the command lease: the robot watches its commanders' liveliness tokens
        "declare_liveliness_subscriber": commanders,
        "liveliness_query": commanders,
    }


IDENTITIES: dict[str, Identity] = {
    i.user: i
    for i in [
        Identity(
            "observer", "watch: subscribe to every stream, query info, list services", _watch()
        ),
        Identity(
            "operator",
            "coordinator and CLI: command robots, call inference/teleop, stream q_d; watch",
            {
                **_watch(),
                "put": (_R["command"], _R["feedforward"], STREAM_DESIRED, TELEOP_TWIST),
                "liveliness_token": (COMMANDERS,),  # holds a robot's command lease
                "query": (*ROBOT_QUERIES, *INFERENCE_QUERIES, TELEOP_RESET),
            },
        ),
        Identity(
            "robot_emulator",
            "serve the robot endpoint of its robot ids (ROBOT_IDS), publish their state",
            _robot_identity("robot_emulator"),
        ),
        Identity(
            "rr_bridge",
            "serve the robot endpoint of a real arm's robot ids (ROBOT_IDS), publish its state",
            _robot_identity("rr_bridge"),
        ),
        Identity(
            "inference",
            "serve filter/ILC/gradient/reload/info, answer q_d streams with q_f",
            _service(
                INFERENCE_QUERIES, [STREAM_DESIRED], [STREAM_FEEDFORWARD, ILC_PROGRESS], "inference"
            ),
        ),
        Identity(
            "teleop",
            "serve teleop reset and info, turn twists into q_d",
            {
                **_service(
                    [TELEOP_RESET, TELEOP_INFO],
                    [TELEOP_TWIST, TELEOP_DESIRED, _R["state"]],
                    [TELEOP_DESIRED],
                    "teleop",
                ),
                # one q_d source per robot: a teleop sees the others, and as the input of a
                # running one it sends that one twists; it stops the robot when input stops
                # (robot/stop) and reads where the robot held (robot/state)
                "put": (TELEOP_DESIRED, TELEOP_TWIST, _R["stop"]),
                "declare_liveliness_subscriber": (alive_pattern("teleop"),),
                "liveliness_query": (alive_pattern("teleop"),),
            },
        ),
    ]
}
SERVICE_IDENTITY = {  # the service name a process announces -> the user it logs in as
    "robot_emulator": "robot_emulator",
    "rr_bridge": "rr_bridge",
    "inference": "inference",
    "teleop": "teleop",
}


@dataclass(frozen=True)
class Link:
    """Another site's router as this router sees it (compose.multihost.yaml): one subject
    that carries what the identities behind that router may do, no more."""

    subject: str  # its subject id here
    match: dict[
        str, list[str]
    ]  # how this router recognises it: {"usernames": [...]} or {"zids": [...]}
    acts_as: tuple[str, ...]  # the identities of the other site


# Two sites (compose.multihost.yaml, config/multihost/): A is the robot's, B the operators'.
# Router B logs in to router A as "site-b"; the link carries no user name at B (B logged in,
# not A), so B recognises it by router A's fixed Zenoh id.
SITE_A_ZID = "a1a1a1a1a1a1a1a1"
SITES: dict[str, tuple[tuple[str, ...], tuple[Link, ...]]] = {
    "a": (
        ("robot_emulator", "rr_bridge", "observer"),
        (Link("site-b", {"usernames": ["site-b"]}, ("operator", "inference", "teleop")),),
    ),
    "b": (
        ("operator", "inference", "teleop", "observer"),
        (Link("site-a", {"zids": [SITE_A_ZID]}, ("robot_emulator", "rr_bridge")),),
    ),
}


def acl_config(users: tuple[str, ...] | None = None, links: tuple[Link, ...] = ()) -> dict:
    """The router's `access_control` block: one allow rule per (identity, message kind), for
    `users` (default: every identity) and the `links` to other sites' routers."""
    users = tuple(IDENTITIES) if users is None else users
    represented = list(dict.fromkeys([*users, *(u for link in links for u in link.acts_as)]))
    rules, policies, rule_ids = [], [], {}
    for user in represented:
        ident, rule_ids[user] = IDENTITIES[user], []
        for kind in MESSAGE_KINDS:
            if pats := ident.patterns(kind):
                rid = f"{ident.user}-{kind}"
                rules.append({"id": rid, "permission": "allow", "flows": ["ingress"],
                              "messages": [kind], "key_exprs": list(pats)})  # fmt: skip
                rule_ids[user].append(rid)
    policies += [{"rules": rule_ids[u], "subjects": [u]} for u in users]
    for link in links:
        ids = [r for u in link.acts_as for r in rule_ids[u]]
        policies.append({"rules": ids, "subjects": [link.subject]})
    rules.append({"id": "receive", "permission": "allow", "flows": ["egress"],
                  "messages": list(MESSAGE_KINDS), "key_exprs": [keys.ALL]})  # fmt: skip
    subjects = [*users, *(link.subject for link in links)]
    policies.append({"rules": ["receive"], "subjects": subjects})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": u, "usernames": [u]} for u in users]
        + [{"id": link.subject, **link.match} for link in links],
        "policies": policies,
    }


def write_into(path: Path, site: str | None = None) -> None:
    """Replace the `access_control` block (the file's last entry) of a router config; `site`
    ("a", "b"): the block of that site's router in compose.multihost.yaml."""
    text = path.read_text()
    marker = "\n  access_control: "
    if marker not in text:
        raise SystemExit(f"{path}: no top-level `access_control:` entry to replace")
    block = acl_config(*SITES[site]) if site else acl_config()
    body = json.dumps(block, indent=2).replace("\n", "\n  ")
    path.write_text(text[: text.index(marker)] + marker + body + ",\n}\n")


if __name__ == "__main__":
    args = sys.argv[1:]
    site = None
    if args[-2:-1] == ["--site"]:
        site, args = args[-1], args[:-2]
    if args[:1] == ["--write"] and len(args) == 2:
        write_into(Path(args[1]), site)
    else:
        print(json.dumps(acl_config(*SITES[site]) if site else acl_config(), indent=2))

"""Which Zenoh config file each process the launcher starts gets, from the one `--zenoh-config`.

Passing the same file to every process is right only without authentication. With it, the
router needs the router side (users file + access control) and every service must log in as
itself, or the allow-list (shared/access.py) refuses its endpoints: a service started with
the router's file would log in as "router" (not a user), one started with the operator's as
"operator" (not allowed to serve), and a router started with a client file has no
authentication at all. So, from the file given:

- none: built-in loopback defaults, the same for every process;
- a router config with a users file (`config/zenoh-secure.json5`): the router gets that file,
  each service `identities/<identity>.json5` next to it, the coordinator's own sessions (and the
  rest of the command) `identities/operator.json5`;
- a client identity (`config/identities/operator.json5`): each service its sibling
  `<identity>.json5`, the coordinator that file; a router is not started from it (it would
  have no authentication): start it with its router config, or pass that to flextrack;
- a client config without credentials (TLS, tuning): that file for every process.

<identity> is the user a service logs in as (`shared.access.SERVICE_IDENTITY`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import zenoh

from shared.access import SERVICE_IDENTITY
from shared.errors import ConfigError  # the one ConfigError (re-exported here)

OPERATOR = "operator"  # the identity of the coordinator and the CLI


def _get(config: zenoh.Config, path: str) -> object:
    return json.loads(config.get_json(path) or "null")


@dataclass(frozen=True)
class ZenohConfigs:
    """The config file of each process, derived from the one given (see the module table)."""

    given: str | None  # the --zenoh-config file, resolved (None: built-in defaults)
    kind: str  # "none", "router" (has a users file), "identity" (client with a user), "plain"

    @classmethod
    def of(cls, config_file: str | None) -> ZenohConfigs:
        if not config_file:
            return cls(None, "none")
        path = str(Path(config_file).resolve())
        try:
            config = zenoh.Config.from_file(path)
        except Exception as exc:
            raise ConfigError(f"cannot read --zenoh-config {config_file}: {exc}") from exc
        if _get(config, "transport/auth/usrpwd/dictionary_file"):
            return cls(path, "router")
        if _get(config, "transport/auth/usrpwd/user"):
            return cls(path, "identity")
        return cls(path, "plain")

    def _identity(self, user: str) -> str:
        assert self.given is not None
        here = Path(self.given).parent
        path = (
            here / "identities" / f"{user}.json5"
            if self.kind == "router"
            else here / (f"{user}.json5")
        )
        if not path.is_file():
            raise ConfigError(
                f"no identity file {path} for user {user!r}: with authentication every "
                f"process logs in as itself (config/identities/<user>.json5 next to the "
                "router config)"
            )
        return str(path)

    def router(self) -> str | None:
        if self.kind == "identity":
            raise ConfigError(
                f"--zenoh-config {self.given} is a client identity: a router started with it "
                "would have no authentication. Start the router with its router config "
                "(python -m services.router --zenoh-config config/zenoh-secure.json5), or "
                "pass that file to flextrack"
            )
        return self.given

    def service(self, service: str) -> str | None:
        """The file a process announcing `service` (its liveliness name) starts with."""
        if self.kind in ("none", "plain"):
            return self.given
        user = SERVICE_IDENTITY.get(service)
        if user is None:
            raise ConfigError(f"service {service!r} has no identity in shared/access.py")
        return self._identity(user)

    def coordinator(self) -> str | None:
        """What the coordinator's own sessions log in with."""
        return self._identity(OPERATOR) if self.kind == "router" else self.given

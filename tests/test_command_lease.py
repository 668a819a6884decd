"""The command lease (shared/command_lease.py): one commander at a time, pure logic."""

from __future__ import annotations

import pytest

from shared.command_lease import CommandLease, NotCommander


def test_first_client_gets_the_lease_and_others_are_refused_naming_it():
    lease = CommandLease(timeout_s=1.0)
    lease.claim("alice", now=0.0)
    with pytest.raises(NotCommander, match="'alice' commands this robot"):
        lease.claim("bob", now=0.1)
    assert lease.current(0.2) == "alice" and lease.refusals == {"bob": 1}
    assert lease.take_refused() and not lease.take_refused()  # flagged once per refusal burst


def test_lease_renews_while_commanding_and_lapses_after_silence():
    lease = CommandLease(timeout_s=1.0)
    for k in range(30):  # 100 Hz for 0.3 s... then at 0.5 s steps for 3 s
        lease.claim("alice", now=k * 0.5)
    assert lease.current(14.5 + 0.9) == "alice"
    assert lease.current(14.5 + 1.1) == ""  # silent longer than timeout_s: free
    lease.claim("bob", now=16.0)
    assert lease.current(16.0) == "bob"


def test_token_gone_frees_the_lease_at_once_only_for_its_holder():
    lease = CommandLease(timeout_s=100.0)
    lease.claim("alice", now=0.0)
    lease.token_gone("bob")  # somebody else leaving changes nothing
    assert lease.current(0.0) == "alice"
    lease.token_gone("alice")
    assert lease.current(0.0) == ""
    lease.claim("bob", now=0.0)


def test_a_request_in_flight_never_lapses():
    clock = [0.0]
    lease = CommandLease(timeout_s=1.0)
    with lease.request("alice", lambda: clock[0]):
        clock[0] = 10.0  # a slow reset move on a real arm
        with pytest.raises(NotCommander):
            lease.claim("bob", now=clock[0])
    assert lease.current(10.5) == "alice"  # the request's end renewed it
    assert lease.current(11.5) == ""


def test_request_claims_eagerly_and_refuses_bad_ids():
    lease = CommandLease()
    lease.claim("alice", now=0.0)
    with pytest.raises(NotCommander):
        lease.request("bob", lambda: 0.1)  # refused before any `with` block runs
    for bad in ("", "a/b", "x" * 65, "*"):
        with pytest.raises(ValueError):
            lease.claim(bad, now=0.0)
    assert lease.current(0.1) == "alice"


def test_admit_gives_a_refused_streams_reason_once_until_a_token_goes() -> None:
    lease = CommandLease(timeout_s=1.0)
    assert lease.admit("alpha-1", 0.0) == (True, "")
    admitted, why = lease.admit("beta-2", 0.1)
    assert not admitted and "alpha-1" in why
    assert lease.admit("beta-2", 0.2) == (False, "")  # refused again, reported once
    lease.token_gone("alpha-1")
    assert lease.admit("beta-2", 0.3) == (True, "")
    admitted, why = lease.admit("alpha-1", 0.4)
    assert not admitted and "beta-2" in why  # the report was re-armed by the token's departure

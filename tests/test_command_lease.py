"""The command lease (shared/command_lease.py): one commander at a time, pure logic."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from shared.codec import decode, encode
from shared.command_lease import CommandLease, NotCommander, mac, sign
from shared.messages import FeedforwardCommand, JointCommand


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


# --- the secret token (issue 25, item 1): the lease is bound to it, not to the public id ----
def _cmd(seq: int, client: str = "alice", q: float = 0.0) -> JointCommand:
    return JointCommand(seq=seq, stamp=0.0, position=np.full(7, q), client=client)


def test_a_signed_lease_refuses_its_own_public_id_without_the_token():
    lease = CommandLease(timeout_s=1.0)
    token = lease.grant("alice", now=0.0)
    lease.claim("alice", now=0.01, msg=sign(_cmd(1), token))
    with pytest.raises(NotCommander, match="unsigned"):
        lease.claim("alice", now=0.02, msg=_cmd(2))  # the id is in every state: not enough
    with pytest.raises(NotCommander, match="forged or revoked"):
        lease.claim("alice", now=0.03, msg=sign(_cmd(3), "0" * 32))  # a guessed token
    forged = sign(_cmd(4), token)
    forged.position[0] = 0.5  # a signed message altered on the way
    with pytest.raises(NotCommander, match="forged"):
        lease.claim("alice", now=0.04, msg=forged)
    assert lease.current(0.05) == "alice" and lease.take_refused()


def test_a_replayed_signed_message_is_refused_but_an_old_seq_with_new_content_is_not():
    lease = CommandLease(timeout_s=1.0)
    token = lease.grant("alice", now=0.0)
    msg = sign(_cmd(7), token)
    lease.claim("alice", now=0.01, msg=msg)
    with pytest.raises(NotCommander, match="replay"):
        lease.claim("alice", now=0.02, msg=msg)
    # a stale seq with other content is the safety filter's to drop (FLAG_STALE_DROPPED)
    lease.claim("alice", now=0.03, msg=sign(_cmd(7, q=0.1), token))


def test_the_signature_survives_the_codec_round_trip():
    token = CommandLease().grant("alice", now=0.0)
    msg = sign(_cmd(5, q=0.123456789), token)
    back = decode(encode(msg), JointCommand, {"J": 7})
    assert back.auth == msg.auth == mac(back, token)


def test_a_feedforward_commands_source_is_signed_with_the_rest():
    """FeedforwardCommand v3 carries `source` (whose stops hold the stream) and `auth`: a
    source rewritten on the way breaks the MAC, so nobody redirects who may stop a stream."""
    lease = CommandLease(timeout_s=1.0)
    token = lease.grant("alice", now=0.0)
    msg = FeedforwardCommand(seq=1, stamp=0.0, index=0, desired=np.zeros(7), client="alice",
                             source="teleop-a")  # fmt: skip
    signed = sign(msg, token)
    back = decode(encode(signed), FeedforwardCommand, {"J": 7})
    assert back.source == "teleop-a" and back.auth == mac(back, token)
    lease.claim("alice", now=0.01, msg=back)
    forged = sign(dataclasses.replace(msg, seq=2), token)
    forged.source = "teleop-b"  # only the source altered on the way
    with pytest.raises(NotCommander, match="forged"):
        lease.claim("alice", now=0.02, msg=forged)


def test_a_token_stays_valid_after_a_pause_until_another_client_is_granted():
    lease = CommandLease(timeout_s=1.0)
    token = lease.grant("alice", now=0.0)
    lease.claim("alice", now=5.0, msg=sign(_cmd(1), token))  # lapsed, nobody else: retaken
    assert lease.current(5.0) == "alice"
    with pytest.raises(NotCommander):
        lease.grant("bob", now=5.5)  # alice holds it
    bob = lease.grant("bob", now=7.0)  # lapsed: bob is granted, alice's token is revoked
    with pytest.raises(NotCommander, match="forged or revoked"):
        lease.claim("alice", now=7.1, msg=sign(_cmd(2), token))
    lease.claim("bob", now=7.2, msg=sign(_cmd(1, "bob"), bob))
    assert lease.grant("bob", now=7.3, token=bob) == bob  # renewal keeps the token


def test_unsigned_commands_take_only_a_free_lease_never_a_signed_one():
    lease = CommandLease(timeout_s=1.0)
    lease.claim("raw", now=0.0)  # an open lease (a raw client that never claimed)
    with pytest.raises(NotCommander):
        lease.claim("other", now=0.1)
    lease.token_gone("raw")
    token = lease.grant("alice", now=0.2)
    with pytest.raises(NotCommander):
        lease.claim("raw", now=0.3)
    with pytest.raises(NotCommander):
        lease.grant("mallory", now=0.4)  # a claim needs the lease free, or the token
    lease.claim("alice", now=0.5, msg=sign(_cmd(1), token))

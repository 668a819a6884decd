"""ILC in time-budgeted chunks: a run continued from its best u with its next step goes on
exactly as if it had never stopped, and the client chains chunks into one run."""

from __future__ import annotations

import numpy as np
import pytest
from fakes.inference import random_model
from fakes.inference import smooth_trajectory as traj

from services.coordinator.clients import inference as client_module
from services.coordinator.clients.inference import InferenceClient
from services.inference.ilc import IlcConfig, run_ilc
from shared.messages import FeedforwardResponse, IlcRequest
from shared.transport import RemoteError

T = 10


@pytest.fixture(scope="module")
def model():
    return random_model("forward", window=T, seed=3)


@pytest.fixture(scope="module")
def q_d():
    return traj(np.random.default_rng(5), 90)


EXACT = "exact"  # the service's adjoint: its line search is what continues across chunks


def _uninterrupted(model, q_d, iterations: int):
    return run_ilc(
        model, q_d,
        config=IlcConfig(max_iterations=iterations, tolerance=0.0, floor=0.0, adjoint=EXACT),
    )  # fmt: skip


def test_a_continued_run_equals_the_uninterrupted_one(model, q_d) -> None:
    whole = _uninterrupted(model, q_d, 6)
    first = run_ilc(model, q_d, config=IlcConfig(max_iterations=2, tolerance=0.0, floor=0.0,
                                                 adjoint=EXACT))  # fmt: skip
    rest = run_ilc(
        model, q_d, u0=first.u,
        config=IlcConfig(max_iterations=4, tolerance=0.0, floor=0.0, initial_step=first.next_step,
                         adjoint=EXACT),
    )  # fmt: skip
    np.testing.assert_allclose(rest.u, whole.u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(first.error_history + rest.error_history[1:], whole.error_history)
    assert first.step_history + rest.step_history == pytest.approx(whole.step_history)


class _BudgetedService:
    """Answers IlcRequests as the service would if its budget allowed `per_chunk` iterations;
    the first chunk is 'killed' once (RemoteError time_budget) to exercise the retry."""

    def __init__(self, model, per_chunk: int) -> None:
        self.model, self.per_chunk, self.killed = model, per_chunk, False
        self.requests, self.replies = [], []

    def __call__(self, session, key, msg: IlcRequest, cls, timeout) -> FeedforwardResponse:
        self.requests.append(msg)
        if not self.killed:
            self.killed = True
            raise RemoteError(key, "time_budget", "ilc stopped at its time budget")
        n = min(self.per_chunk, msg.max_iterations)
        cfg = IlcConfig(
            max_iterations=n, tolerance=msg.tolerance, floor=0.0, initial_step=msg.initial_step,
            adjoint=EXACT,
        )  # fmt: skip
        res = run_ilc(self.model, msg.desired, u0=msg.initial, config=cfg)
        cut = res.iterations == n < msg.max_iterations
        reply = FeedforwardResponse(
            seq=msg.seq, stamp=0.0, feedforward=res.u, error_history=list(res.error_history),
            seconds=res.seconds, stopped="time_budget" if cut else "", next_step=res.next_step,
        )  # fmt: skip
        self.replies.append(reply)
        return reply


def test_the_client_chains_budgeted_chunks_into_one_run(model, q_d, monkeypatch) -> None:
    service = _BudgetedService(model, per_chunk=2)
    monkeypatch.setattr(client_module, "request", service)
    monkeypatch.setattr(client_module.time, "sleep", lambda s: None)
    reply = InferenceClient(session=None, robot="r").ilc(q_d, max_iterations=7, tolerance=0.0)
    whole = _uninterrupted(model, q_d, 7)
    np.testing.assert_allclose(reply.feedforward, whole.u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(reply.error_history, whole.error_history)
    assert reply.stopped == ""
    # one killed attempt, then chunks of 2 + 2 + 2 + 1 iterations, each asking for what is left
    assert [r.max_iterations for r in service.requests] == [7, 7, 5, 3, 1]
    for reply_k, next_request in zip(service.replies, service.requests[2:], strict=False):
        assert next_request.initial_step == reply_k.next_step
        np.testing.assert_array_equal(next_request.initial, reply_k.feedforward)


def test_no_iteration_within_the_budget_is_an_error_not_q_d(q_d, monkeypatch) -> None:
    """A loaded host where the first pass alone eats the budget must not pass q_d off as the
    ILC's result (a study would record it as RNN + ILC)."""

    def out_of_time(session, key, msg, cls, timeout):
        return FeedforwardResponse(
            seq=msg.seq, stamp=0.0, feedforward=msg.desired, error_history=[1.0], seconds=3.8,
            stopped="time_budget",
        )  # fmt: skip

    monkeypatch.setattr(client_module, "request", out_of_time)
    with pytest.raises(RemoteError, match="not one ILC iteration fits") as err:
        InferenceClient(session=None, robot="r").ilc(q_d, max_iterations=5)
    assert err.value.code == "time_budget" and "\n" not in str(err.value)

"""The feedforward methods compared in the studies: one `Method` entry each.

A method is a name, the title the tables print, the colour the figures draw it in, and how
its feedforward q_f is computed from the desired trajectory q_d. Adding a method (a linear
baseline, say) is one `register(Method(...))` call: the studies, the CLI's `--methods`, the
report's tables and figures all read this registry.

- baseline:            q_f = q_d
- linear:              q_f = least-squares linear FIR of q_d over the BRNN's window, fitted on
                       the same dataset (inference service, model "linear"): what a linear
                       filter already gets, the bar every learned method is measured against
- rnn_ilc:             ILC on the learned forward GRU (inference service)
- brnn:                q_f = BRNN(q_d) (inference service)
- rnn_ilc+robot_ilc:   rnn_ilc, then N more ILC iterations on the robot itself
- brnn+robot_ilc:      brnn, then N more ILC iterations on the robot itself
- limit:               ILC on the robot from q_d until it stops improving: the best
                       feedforward this robot allows, for reference
- brnn_realtime:       the BRNN streamed in real time (teleop study only; no lockstep q_f)

`realtime` says how the teleop study (Table IV) runs a method on its one q_d stream
(`RealtimePlay`): the compensated run streams a model live (brnn_realtime); a replay plays the
recorded q_d again, q_f = q_d (baseline, twice: the second is the noise floor) or q_f = a
model of the inference service on the whole recorded stream (linear). Adding a real-time
method is one entry with its `realtime`: the scripted study and the live session read them.

`learned` marks the methods that use a learned model: the report gives each its gain over
`linear` in points.

Every other inverse model kind of the inference service's registry (services/inference/
kinds.py, read through `runs.training.model_kinds`) becomes a method by `register_model_kinds`:
q_f = that model applied to q_d, under the method name, title and colour its entry gives.
The paper's kinds above are named by their entries (`method` "linear", "brnn", "rnn_ilc").
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from services.coordinator.science.registry import Registry
from services.coordinator.science.robot_ilc import RobotIlcConfig, robot_ilc
from shared.robot import Robot
from shared.robot_description import ArmDescription

Progress = Callable[[str], None]


class Inference(Protocol):
    """What the learned methods need of the inference service (clients.inference)."""

    def filter(self, desired: np.ndarray, model: str = "inverse"): ...
    def ilc(
        self,
        desired: np.ndarray,
        initial=None,
        max_iterations: int = 50,
        tolerance: float = 1e-4,
        progress=None,
    ): ...
    def gradient(self, command: np.ndarray, error: np.ndarray) -> np.ndarray: ...


class MethodSettings(Protocol):
    """What the methods read of a study's settings (science.experiments.ExperimentConfig, which
    imports this module: a Protocol here keeps the dependency one way)."""

    @property
    def model_ilc_iterations(self) -> int: ...
    @property
    def robot_ilc_iterations(self) -> int: ...
    @property
    def limit_iterations(self) -> int: ...


def quiet(_: str) -> None:
    """A Progress that says nothing."""
    pass


@dataclass
class FeedforwardInputs:
    """Everything a method may use to compute q_f for one desired trajectory. Computed q_f are
    cached per study, so a method built on another (`brnn+robot_ilc`) reuses its result."""

    desired: np.ndarray  # q_d, N x J, rad
    robot: Robot
    inference: Inference | None
    cfg: MethodSettings
    arm: ArmDescription
    log: Progress = quiet
    cache: dict[str, np.ndarray] = field(default_factory=dict)

    def clamp(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.arm.lower, self.arm.upper)

    def service(self, method: str) -> Inference:
        if self.inference is None:
            raise RuntimeError(f"method {method} needs the inference service")
        return self.inference

    def compute(self, method: str) -> tuple[np.ndarray, dict]:
        """q_f and notes of `method` (cached for the methods built on it)."""
        q_f, notes = get_method(method).compute(self)
        self.cache[method] = q_f
        return q_f, notes

    def feedforward_of(self, method: str) -> np.ndarray:
        """q_f of another method: the cached one, or computed now (its notes dropped)."""
        if method not in self.cache:
            self.compute(method)
        return self.cache[method]


Feedforward = Callable[[FeedforwardInputs], tuple[np.ndarray, dict]]

COMPENSATED, REPLAY = "compensated", "replay"  # the teleop study's two kinds of real-time run


@dataclass(frozen=True)
class RealtimePlay:
    """How the teleop study runs a method in real time, on the one q_d stream a person (or
    a script) drives: the compensated run, or a replay of its recorded q_d."""

    run: str  # COMPENSATED: the live run, q_f streamed from `model`; REPLAY: the q_d replayed
    model: str | None = None  # the inference model giving q_f (None: q_f = q_d, no model)
    floor: bool = False  # replayed twice: the second replay is the run-to-run noise floor


@dataclass(frozen=True)
class Method:
    name: str
    title: str  # the column title in tables and the legend in figures
    color: str  # matplotlib colour
    feedforward: Feedforward | None  # None: computed elsewhere (real time), not in lockstep
    default: bool = True  # run by the lockstep studies when --methods is not given
    learned: bool = False  # uses a learned model (the report's gain over `linear`)
    checkpoints: bool | None = None  # needs the inference service's trained models (None: learned)
    realtime: RealtimePlay | None = None  # its run in the teleop study (None: not in Table IV)

    @property
    def needs_models(self) -> bool:
        return self.learned if self.checkpoints is None else self.checkpoints

    def compute(self, inputs: FeedforwardInputs) -> tuple[np.ndarray, dict]:
        if self.feedforward is None:
            raise ValueError(f"method {self.name!r} has no lockstep feedforward")
        return self.feedforward(inputs)


def lockstep_methods() -> tuple[str, ...]:
    """Names of the methods a lockstep study runs by default, in registry order."""
    return tuple(m.name for m in REGISTRY.values() if m.feedforward is not None and m.default)


REGISTRY: Registry[Method] = Registry("method", lambda: list(lockstep_methods()))
register = REGISTRY.register
get_method = REGISTRY.get_or_fail


def realtime_methods(run: str) -> list[Method]:
    """The methods the teleop study runs as `run` (COMPENSATED, REPLAY), in registry order."""
    return [m for m in REGISTRY.values() if m.realtime is not None and m.realtime.run == run]


def compensated_method() -> Method:
    """The method of the teleop study's compensated run (the model streamed live)."""
    return realtime_methods(COMPENSATED)[0]


def baseline_replay_method() -> Method:
    """The replay with q_f = q_d: a live run without compensation is recorded as it."""
    return next(m for m in realtime_methods(REPLAY) if m.realtime.model is None)


def method_title(name: str) -> str:
    return REGISTRY[name].title if name in REGISTRY else name


def method_color(name: str) -> str | None:
    return REGISTRY[name].color if name in REGISTRY else None


def _every(iteration: int, total: int, log: Progress, text: str, step: int = 10) -> None:
    """Log every `step`-th iteration (and the first and last): progress without a flood."""
    if iteration % step == 0 or iteration in (0, 1, total):
        log(text)


def _baseline(x: FeedforwardInputs) -> tuple[np.ndarray, dict]:
    return x.desired.copy(), {}


def inverse_filter(method: str, model: str) -> Feedforward:
    """q_f = the inference service's inverse model `model` applied to q_d (BRNN, linear)."""

    def compute(x: FeedforwardInputs) -> tuple[np.ndarray, dict]:
        reply = x.service(method).filter(x.desired, model=model)
        return x.clamp(reply.feedforward), {"model_fingerprint": reply.model_fingerprint}

    return compute


def _rnn_ilc(x: FeedforwardInputs) -> tuple[np.ndarray, dict]:
    reply = x.service("rnn_ilc").ilc(
        x.desired,
        max_iterations=x.cfg.model_ilc_iterations,
        progress=lambda p: _every(
            p.iteration,
            p.max_iterations,
            x.log,
            f"model ILC {p.iteration}/{p.max_iterations}: error {p.error:.4f} rad",
        ),
    )
    notes = {
        "model_error_history": list(reply.error_history),
        "model_fingerprint": reply.model_fingerprint,
    }
    return x.clamp(reply.feedforward), notes


def robot_plant(robot: Robot, start: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """One open-loop trial of an input u on the robot (lockstep trajectory mode)."""
    return lambda u: robot.run_trajectory(u, start=start, reset=True).position


def _ilc_on_robot(
    x: FeedforwardInputs, name: str, initial: np.ndarray, iterations: int
) -> tuple[np.ndarray, dict]:
    result = robot_ilc(
        robot_plant(x.robot, x.desired[0]),
        x.desired,
        initial=initial,
        clamp=x.clamp,
        config=RobotIlcConfig(iterations=iterations),
        progress=lambda it, e: x.log(
            f"{name}: robot ILC iteration {it}/{iterations}: open-loop error {e:.4f} rad"
        ),
    )
    return result.input, {
        "robot_error_history": result.errors,
        "robot_trials": result.trials,
        "robot_repeat_l2": result.repeat_l2,
        "robot_repeat_error_spread": result.repeat_error_spread,
    }


def then_robot_ilc(base: str) -> Feedforward:
    """`base`'s q_f refined by cfg.robot_ilc_iterations ILC iterations on the robot."""
    name = f"{base}+robot_ilc"
    return lambda x: _ilc_on_robot(x, name, x.feedforward_of(base), x.cfg.robot_ilc_iterations)


def _limit(x: FeedforwardInputs) -> tuple[np.ndarray, dict]:
    return _ilc_on_robot(x, "limit", x.desired, x.cfg.limit_iterations)


register(
    Method(
        "baseline",
        "Baseline feedback",
        "tab:red",
        _baseline,
        realtime=RealtimePlay(REPLAY, floor=True),
    )
)
register(
    Method(
        "linear",
        "Linear FIR + feedback",
        "tab:purple",
        inverse_filter("linear", "linear"),
        checkpoints=True,
        realtime=RealtimePlay(REPLAY, model="linear"),
    )
)
register(Method("rnn_ilc", "RNN + ILC + feedback", "tab:blue", _rnn_ilc, learned=True))
register(
    Method("brnn", "BRNN + feedback", "tab:green", inverse_filter("brnn", "inverse"), learned=True)
)
register(
    Method(
        "rnn_ilc+robot_ilc",
        "RNN + ILC + robot ILC + feedback",
        "tab:cyan",
        then_robot_ilc("rnn_ilc"),
        learned=True,
    )
)
register(
    Method(
        "brnn+robot_ilc",
        "BRNN + robot ILC + feedback",
        "tab:olive",
        then_robot_ilc("brnn"),
        learned=True,
    )
)
register(Method("limit", "Robot ILC limit + feedback", "tab:gray", _limit))
register(
    Method(
        "brnn_realtime",
        "BRNN (real time) + feedback",
        "tab:green",
        None,
        learned=True,
        realtime=RealtimePlay(COMPENSATED, model="inverse"),
    )
)


def register_model_kinds(kinds: Iterable[dict]) -> list[str]:
    """A lockstep method for every inverse model kind (a `model_kinds()` entry) that has none
    yet: q_f = the inference service's model of that kind applied to q_d. The methods added."""
    added = []
    for kind in kinds:
        method = kind.get("method") or kind["name"]
        if kind.get("role") != "inverse" or method in REGISTRY:
            continue
        feedforward = inverse_filter(method, kind["name"])
        title = kind.get("title") or method
        color = kind.get("color") or "tab:brown"
        learned = bool(kind.get("learned", True))
        register(Method(method, title, color, feedforward, learned=learned, checkpoints=True))
        added.append(method)
    return added


def is_learned(name: str) -> bool:
    return name in REGISTRY and REGISTRY[name].learned

"""The inference service: BRNN filter, RNN + ILC, model gradient and the real-time BRNN stream.

    python -m services.inference --robot baxter --models runs/models
    python -m services.inference --robot baxter --models runs/models \\
        --connect tcp/127.0.0.1:7447 --instance 0 --ilc-adjoint lti
    FLEXTRACK_ZENOH_CONNECT=tcp/10.0.0.5:7447 python -m services.inference --models /data/models

It starts without checkpoints too (reporting that, refusing filter/ILC requests with a clear
message) so `flextrack up` works before training; `flextrack train` then a ReloadRequest
(InferenceClient.reload) loads them without a restart. Announces liveliness as "inference"
once every endpoint is declared; exits cleanly on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import torch

from services.inference.ilc import ADJOINTS, IlcConfig
from services.inference.registry import ModelRegistry
from services.inference.service import InferenceConfig, InferenceService
from services.inference.worker import ComputeWorker
from shared.keys import DEFAULT_ROBOT
from shared.realtime import apply_realtime_priority
from shared.robot_description import load_arm
from shared.transport import Node, add_zenoh_arguments, settings_from_args

log = logging.getLogger("flextrack.inference")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m services.inference", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--robot", default=DEFAULT_ROBOT, help="robot id (key prefix)")
    p.add_argument("--instance", default=None, help="instance id (default: random)")
    p.add_argument("--models", type=Path, default=Path("runs/models"),
                   help="directory with forward.pt / inverse.pt (default runs/models)")  # fmt: skip
    # 1 by default: on a 2-core machine shared with the emulator, 2 OpenMP threads were
    # measured up to 15x slower (spinning on a busy core); the stream runs on the other core.
    p.add_argument("--threads", type=int, default=1,
                   help="torch intra-op threads for ILC and whole-trajectory passes")  # fmt: skip
    p.add_argument("--models-root", type=Path, default=None,
                   help="reload requests may load only from here or below "
                   "(default: --models)")  # fmt: skip
    d = InferenceConfig(robot=DEFAULT_ROBOT, models_dir=Path())
    p.add_argument("--max-ilc-iterations", type=int, default=d.max_ilc_iterations)
    p.add_argument("--max-samples", type=int, default=d.max_samples,
                   help="N cap of one filter/gradient/ILC request")  # fmt: skip
    p.add_argument("--ilc-time-budget", type=float, default=d.ilc_time_budget_s,
                   help="s: an ILC request stops here with its best result")  # fmt: skip
    p.add_argument("--request-budget", type=float, default=d.request_budget_s,
                   help="s: any request still computing then is ended (time_budget)")  # fmt: skip
    p.add_argument("--ilc-adjoint", choices=list(ADJOINTS), default=d.ilc_adjoint,
                   help="ILC direction: Gauss-Newton (default; services/inference/"
                   "gauss_newton.py: a few forward passes and one Jacobian), steepest "
                   "descent on the exact VJP of the GRU, or the paper's time-reversed LTI "
                   "adjoint")  # fmt: skip
    p.add_argument("--ilc-floor", type=float, default=IlcConfig.floor,
                   help="rad RMS: ILC stops below this model-predicted error")  # fmt: skip
    p.add_argument("--fit-threshold", type=float, default=d.fit_threshold,
                   help="a model whose fit figure on a run (its worst joint's prediction "
                   "error over its test set's, over the path's difficulty) is over this no "
                   "longer fits the robot (default 0: each model kind's measured threshold, "
                   "services/inference/fit_check.py)")  # fmt: skip
    p.add_argument("--rt-priority", type=int, metavar="N",
                   help="SCHED_FIFO priority 1-99 for the stream thread")  # fmt: skip
    add_zenoh_arguments(p)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    settings = settings_from_args(args)
    torch.set_num_threads(max(1, args.threads))
    # The stream thread must not wait out the default 5 ms GIL switch interval behind the
    # other threads (queryables, Zenoh's): hand the GIL over ten times sooner.
    sys.setswitchinterval(0.0005)
    arm = load_arm()
    registry = ModelRegistry(arm.fingerprint(), arm.dof)
    report = registry.load(args.models)
    if not report.models:
        log.warning(
            "no models in %s yet (train with `flextrack train forward|inverse`, then reload); "
            "serving, but filter/ILC/stream requests are refused until then",
            args.models,
        )
    config = InferenceConfig(
        robot=args.robot,
        models_dir=args.models,
        models_root=args.models_root,
        max_ilc_iterations=args.max_ilc_iterations,
        max_samples=args.max_samples,
        ilc_time_budget_s=args.ilc_time_budget,
        request_budget_s=args.request_budget,
        ilc_adjoint=args.ilc_adjoint,
        ilc_floor=args.ilc_floor,
        fit_threshold=args.fit_threshold,
    )
    worker = ComputeWorker(args.models, arm.fingerprint(), arm.dof, threads=max(1, args.threads))
    # after the worker started (it must not import torch at FIFO), before the session (so
    # Zenoh's threads and the stream inherit it; the queryables opt out, see Node.serve)
    apply_realtime_priority(args.rt_priority)
    try:
        with Node(settings, robot=args.robot, service="inference", instance=args.instance) as node:
            node.install_signal_handlers()
            service = InferenceService(node, config, registry, worker)
            service.declare()
            node.announce()
            log.info(
                "inference for robot %s serving (models: %s; compute worker pid %s)",
                args.robot, sorted(report.models), worker.pid,
            )  # fmt: skip
            try:
                node.wait_for_shutdown()
            finally:
                service.close()
    finally:
        worker.close()


if __name__ == "__main__":
    main()

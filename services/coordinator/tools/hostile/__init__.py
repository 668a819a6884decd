"""The hostile-input and fault campaign behind `flextrack bench hostile` (issue 12).

Starts its own router on a free loopback port, two emulators, the inference service (with
random checkpoints of the paper's size) and teleop, then attacks them from its own sessions.
All traffic goes to 127.0.0.1, every phase is bounded in count and time, and every process is
stopped at the end.

    report = run_campaign(Path("/tmp/hostile"), CampaignConfig(), log=print)

Phases (one module each), and what they count:
- fuzz.py: random bytes, truncated and oversized msgpack, wrong types/versions (v = 1.0, True),
  NaN/inf, wrong shapes on every input key and queryable (`messages`); then, on the open
  router, far out-of-limit commands and step/reset/reload requests on every wildcard form of
  the robot and inference keys: `unauthorized_accepted` counts any the services acted on (a
  state applying an attack command, a reply that is not a refusal)
- floods.py: `flood_s` at `flood_hz` on one key at a time (robot/command, robot/step, the
  inference stream, teleop/twist, inference/info), sent by a process of its own, while `info`
  of the emulator and of inference is asked every 50 ms from this one: `info_stall_s` is the
  slowest answer
- faults.py: over-cap trajectory, filter, ILC, reload outside the root (`max_refusal_s`);
  requests at the caps (their seconds: no request may hold a service over 5 s); collection on
  two emulators, one SIGKILLed after its first trajectory: detection time, lost and
  duplicated trajectories
- acl.py (secure router, config/zenoh-secure.json5): an observer and an operator put commands
  and query step/reset on every wildcard form; an accepted one counts as unauthorised too (the
  operator's exact key is authorised and must work)
- throughout: every robot state is checked against the joint limits (`limit_violations`), and
  at the end every service must still run and answer (`crashes`); report.py holds the counts
"""

from services.coordinator.tools.hostile.campaign import run_campaign
from services.coordinator.tools.hostile.common import CampaignConfig
from services.coordinator.tools.hostile.report import Counts

__all__ = ["CampaignConfig", "Counts", "run_campaign"]

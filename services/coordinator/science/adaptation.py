"""How much of a changed arm's lost tracking adapting won back (issue 29): plain numbers.

    recovery(nominal=63.2, adapted=80.1, reference=84.0)
    # Recovery(recovery_pct=95.4, gap_closed_pct=81.3)

Each argument is a mean per-joint l2 reduction (%) on the same unseen paths of the changed
arm: the nominal models, the adapted ones, and the reference (models trained from scratch on
that arm, or the robot ILC limit). `recovery_pct` is the adapted reduction as a share of the
reference's, the issue's definition ("recovers >= 80 % of the improvement that models
trained from scratch reach"); `gap_closed_pct` the stricter share of the ground between the
nominal models and the reference that adapting won back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Recovery:
    recovery_pct: float
    gap_closed_pct: float  # nan when the nominal models already reach the reference


def recovery(nominal: float, adapted: float, reference: float) -> Recovery:
    """Recovery of `adapted` between `nominal` and `reference` (all % reductions)."""
    share = 100.0 * adapted / reference if reference > 0 else math.nan
    gap = reference - nominal
    closed = 100.0 * (adapted - nominal) / gap if gap > 1e-9 else math.nan
    return Recovery(share, closed)


def mean_over_paths(reductions: dict[str, float]) -> float:
    """The mean of per-path reductions (the paths weigh equally)."""
    if not reductions:
        return math.nan
    return sum(reductions.values()) / len(reductions)

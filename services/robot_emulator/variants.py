"""Changed arms: the plant variants a user meets after training (issue 29).

    variant_config("payload-2kg")           # the `baxter` plant with a 2 kg tool
    variant_config("unit-7")                # a second Baxter, unit seed 7
    variant_config("worn", seed=3)          # a worn gearbox; any field can be overridden
    python -m services.robot_emulator --variant unit-7

Each variant is a set of `EmulatorConfig` overrides applied on top of the `baxter` profile.
The servo's own models (gravity feedforward, gain tuning) stay those of the nominal arm: a
changed arm runs the same firmware, which does not know what changed. Values and reasons:

- `payload-2kg`: a 2 kg tool at the gripper the gravity model does not know about. Baxter's
  published payload is 2.2 kg (Rethink Robotics hardware spec); 2 kg is a heavy gripper plus
  part, the case the issue measured.
- `unit-<seed>`: a second unit of the same model. Each parameter of each joint is drawn, from
  the unit seed, uniformly within `UNIT_SPREAD` (relative to the nominal value). Chosen:
  +-10 % on spring rate is the common commercial tolerance of torsion springs; gear friction,
  damping and hysteresis vary by tens of % between gearboxes of one batch; backlash by a
  factor within a precision grade; the uncalibrated gravity-model error and the unmodelled
  cabling mass differ by unit.
- `worn`: a worn gearbox on every joint (`WORN_SCALE`). Chosen: wear and aged lubricant
  double the gear friction (Coulomb and breakaway) and raise motor-side damping by half;
  tooth wear grows the backlash 4x (0.9 to 3.6 mrad, 0.2 deg).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from services.robot_emulator.config import EmulatorConfig, plant_config

NOMINAL = "nominal"
FIXED_VARIANTS = ("payload-2kg", "worn")
UNIT_PREFIX = "unit-"

# Relative half-width of the uniform draw per parameter of a second unit (`unit-<seed>`).
UNIT_SPREAD: dict[str, float] = {
    "spring_stiffness": 0.10,
    "spring_damping": 0.30,
    "spring_hysteresis_torque": 0.30,
    "rotor_inertia": 0.05,
    "motor_damping": 0.30,
    "motor_coulomb_friction": 0.30,  # the breakaway torque scales with it (same draw)
    "link_viscous_friction": 0.30,
    "gear_backlash": 0.50,
    "gravity_comp_error": 0.50,  # of the nominal 10 %: 5-15 %
    "payload_kg": 0.50,  # of the nominal 0.3 kg of cabling and fingers: 0.15-0.45 kg
}

# Multipliers of the worn gearbox (`worn`).
WORN_SCALE: dict[str, float] = {
    "motor_coulomb_friction": 2.0,
    "motor_static_friction": 2.0,
    "motor_damping": 1.5,
    "gear_backlash": 4.0,
}


def variant_names() -> str:
    """The variant names for help texts and errors."""
    return f"{NOMINAL}, {', '.join(FIXED_VARIANTS)}, {UNIT_PREFIX}<seed>"


def variant_overrides(name: str, base: EmulatorConfig | None = None) -> dict:
    """`EmulatorConfig` overrides of the variant `name` relative to `base` (default: the
    `baxter` profile). `ValueError` (one line) on an unknown name."""
    base = base or plant_config("baxter")
    if name == NOMINAL:
        return {}
    if name == "payload-2kg":
        return {"payload_kg": 2.0}
    if name == "worn":
        return {f: _scaled(getattr(base, f), s) for f, s in WORN_SCALE.items()}
    if name.startswith(UNIT_PREFIX) and name[len(UNIT_PREFIX) :].isdigit():
        return _unit(base, int(name[len(UNIT_PREFIX) :]))
    raise ValueError(f"unknown arm variant {name!r}; choose from {variant_names()}")


def variant_config(name: str, plant: str = "baxter", **overrides) -> EmulatorConfig:
    """The plant profile `plant` changed into variant `name`, then `overrides` applied."""
    base = plant_config(plant)
    changed = replace(base, **variant_overrides(name, base), variant=name)
    return replace(changed, **overrides)


def _unit(base: EmulatorConfig, unit_seed: int) -> dict:
    """Every `UNIT_SPREAD` parameter of `base` drawn within its spread from `unit_seed`
    (joints independent; the breakaway friction keeps its ratio to Coulomb)."""
    rng = np.random.default_rng(np.random.SeedSequence([29, unit_seed]))
    out: dict = {}
    for field_name, spread in UNIT_SPREAD.items():
        value = getattr(base, field_name)
        n = len(value) if isinstance(value, tuple) else 1
        factors = 1.0 + spread * rng.uniform(-1.0, 1.0, n)
        out[field_name] = _scaled(value, factors)
    friction_factor = np.divide(out["motor_coulomb_friction"], base.motor_coulomb_friction)
    out["motor_static_friction"] = _scaled(base.motor_static_friction, friction_factor)
    return out


def _scaled(value: float | tuple, factor: float | np.ndarray) -> float | tuple:
    """`value` (a number or a per-joint tuple) times `factor`, in the same form."""
    scaled = np.asarray(value, dtype=float) * factor
    if isinstance(value, tuple):
        return tuple(float(v) for v in np.broadcast_to(scaled, (len(value),)))
    return float(np.ravel(scaled)[0])

"""The changed-arm plant variants (services/robot_emulator/variants.py)."""

from __future__ import annotations

import numpy as np
import pytest

from services.robot_emulator.__main__ import build_parser, config_from_args
from services.robot_emulator.config import plant_config
from services.robot_emulator.variants import (
    UNIT_SPREAD,
    WORN_SCALE,
    variant_config,
    variant_overrides,
)

NOMINAL = plant_config("baxter")


def test_nominal_is_the_profile_unchanged() -> None:
    assert variant_overrides("nominal") == {}
    assert variant_config("nominal") == NOMINAL


def test_payload_variant_carries_two_kilograms() -> None:
    config = variant_config("payload-2kg")
    assert config.payload_kg == 2.0 and config.variant == "payload-2kg"
    assert config.spring_stiffness == NOMINAL.spring_stiffness


def test_worn_gearbox_scales_friction_and_backlash() -> None:
    config = variant_config("worn")
    for name, scale in WORN_SCALE.items():
        np.testing.assert_allclose(
            getattr(config, name), np.multiply(getattr(NOMINAL, name), scale)
        )
    assert config.spring_stiffness == NOMINAL.spring_stiffness


@pytest.mark.parametrize("seed", [1, 2, 17])
def test_second_unit_draws_every_parameter_within_its_spread(seed: int) -> None:
    config = variant_config(f"unit-{seed}")
    for name, spread in UNIT_SPREAD.items():
        ratio = np.divide(getattr(config, name), getattr(NOMINAL, name))
        assert np.all(np.abs(ratio - 1.0) <= spread + 1e-12), name
        assert np.any(np.abs(ratio - 1.0) > 1e-6), f"{name} was not drawn"
    static_ratio = np.divide(config.motor_static_friction, config.motor_coulomb_friction)
    np.testing.assert_allclose(
        static_ratio, np.divide(NOMINAL.motor_static_friction, NOMINAL.motor_coulomb_friction)
    )


def test_a_unit_is_reproducible_and_units_differ() -> None:
    assert variant_config("unit-3") == variant_config("unit-3")
    assert variant_config("unit-3").spring_stiffness != variant_config("unit-4").spring_stiffness


@pytest.mark.parametrize("name", ["bogus", "unit-", "unit-x", "payload-3kg"])
def test_unknown_variant_is_one_clear_error(name: str) -> None:
    with pytest.raises(ValueError, match="unknown arm variant"):
        variant_overrides(name)


def test_emulator_command_line_builds_the_variant_and_keeps_explicit_flags() -> None:
    args = build_parser().parse_args(["--variant", "payload-2kg", "--seed", "4"])
    config = config_from_args(args)
    assert config.variant == "payload-2kg" and config.payload_kg == 2.0 and config.seed == 4
    args = build_parser().parse_args(["--variant", "worn", "--payload", "1.0"])
    assert config_from_args(args).payload_kg == 1.0

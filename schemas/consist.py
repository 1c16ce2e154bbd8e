"""Consists (train types): cars, masses, bogies, wheels (SPEC §3)."""

from typing import Self

from pydantic import Field, model_validator

from schemas.common import ConfigModel


class Car(ConfigModel):
    """One car of a consist, described front to back."""

    name: str = Field(min_length=1, max_length=64)
    mass_t: float = Field(gt=0.0, le=300.0, description="Car mass in service (t).")
    length_m: float = Field(gt=1.0, le=60.0, description="Car length over couplers (m).")
    bogie_centres_m: tuple[float, ...] = Field(
        min_length=1, max_length=4,
        description="Bogie pivot positions from the car's front end, front to back (m).",
    )
    bogie_wheelbase_m: float = Field(
        gt=0.5, le=5.0, description="Distance between the outer axles of a bogie (m).",
    )
    axles_per_bogie: int = Field(2, ge=1, le=4, description="Axles (wheelsets) per bogie.")
    wheel_radius_m: float = Field(
        0.43, gt=0.2, lt=0.7, description="Nominal rolling radius r0 of the wheels (m).",
    )

    @model_validator(mode="after")
    def _bogies_inside_car(self) -> Self:
        positions = self.bogie_centres_m
        if any(b <= a for a, b in zip(positions, positions[1:], strict=False)):
            raise ValueError(f"bogie_centres_m must increase front to back, got {positions}")
        if positions[0] < 0.0 or positions[-1] > self.length_m:
            raise ValueError(
                f"bogie_centres_m {positions} must lie within the car (0..{self.length_m} m)"
            )
        return self

    @property
    def axle_count(self) -> int:
        """Number of wheelsets of the car."""
        return len(self.bogie_centres_m) * self.axles_per_bogie

    @property
    def semi_wheelbase_m(self) -> float:
        """Half the bogie wheelbase, the lever of the angle of attack (m)."""
        return 0.5 * self.bogie_wheelbase_m


class Consist(ConfigModel):
    """A train type: cars front to back plus the running limits of the speed profile."""

    id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    description: str = ""
    cars: tuple[Car, ...] = Field(min_length=1, max_length=32)
    max_speed_kmh: float = Field(gt=0.0, le=400.0, description="Maximum speed of the train (km/h).")
    acceleration_m_s2: float = Field(
        0.9, gt=0.0, le=3.0, description="Acceleration limit of the speed profile (m/s²).",
    )
    braking_m_s2: float = Field(
        1.0, gt=0.0, le=3.0, description="Service braking limit of the speed profile (m/s²).",
    )
    frontal_area_m2: float = Field(
        10.0, gt=0.0, le=30.0, description="Frontal area A_f for aerodynamic drag (m²).",
    )

    @property
    def length_m(self) -> float:
        """Train length (m)."""
        return sum(car.length_m for car in self.cars)

    @property
    def mass_t(self) -> float:
        """Train mass (t)."""
        return sum(car.mass_t for car in self.cars)

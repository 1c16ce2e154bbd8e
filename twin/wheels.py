"""Which wheels can be in flange contact: the leading wheelset of every bogie (seed 000, SPEC §1)."""

from dataclasses import dataclass

from schemas.consist import Consist


@dataclass(frozen=True)
class GuidingWheelset:
    """The leading wheelset of one bogie, in the direction of travel."""

    car: int  # index of the car in the consist's own (front-to-back) order
    bogie: int  # index of the bogie within the car, in the consist's order
    offset_m: float  # distance behind the front of the train in the direction of travel
    axle_mass_kg: float  # car mass / its number of wheelsets
    semi_wheelbase_m: float
    wheel_radius_m: float


def guiding_wheelsets(consist: Consist, *, reverse: bool = False) -> list[GuidingWheelset]:
    """Leading wheelsets of every bogie, front of the train first.

    Running the consist the other way (``reverse``) turns the car order round and makes the
    other outer axle of each bogie lead.
    """
    wheelsets: list[GuidingWheelset] = []
    front = 0.0
    cars = list(enumerate(consist.cars))
    if reverse:
        cars.reverse()
    for car_index, car in cars:
        bogies = list(enumerate(car.bogie_centres_m))
        if reverse:
            bogies = [(b, car.length_m - pos) for b, pos in reversed(bogies)]
        for bogie_index, centre in bogies:
            wheelsets.append(
                GuidingWheelset(
                    car=car_index,
                    bogie=bogie_index,
                    offset_m=front + centre - car.semi_wheelbase_m,
                    axle_mass_kg=car.mass_t * 1000.0 / car.axle_count,
                    semi_wheelbase_m=car.semi_wheelbase_m,
                    wheel_radius_m=car.wheel_radius_m,
                )
            )
        front += car.length_m
    return wheelsets

"""The parameters a calibration may fit, their bounds and the scaled space the optimiser sees.

Names are the line config's own, dotted: ``transport.k_consume_mg_per_j`` is
``parameters.transport.k_consume_mg_per_j`` of ``schemas.line.LineConfig``. Every fittable
parameter is positive, so the optimiser works on ``z = ln(value / start)``: a step in ``z``
is a relative change, the parameters' different magnitudes (0.003 mg/J beside 0.45) need no
hand-set scales, the fit can never leave the positive range, and the start is ``z = 0`` (the
trust region then starts at a radius of 1, a factor e, not at the size of ``ln(0.003)``).
The bounds are the schema's own (``schemas.parameters``: ``ge``/``gt``/``le``/``lt``), in
``z``; a strict bound (``gt``, ``lt``) is moved inside by ``STRICT_MARGIN``. A point that
breaks a cross-check of the schema (``mu_lub < mu_dry``) is refused by ``check``.

Only one parameter set per line exists in the config (``schemas.line.LineConfig.parameters``):
there are no per-curve parameters to fit, so calibration is per line (docs/model.md,
"Calibration").
"""

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import annotated_types
import numpy as np
import numpy.typing as npt
from pydantic import ValidationError

from schemas.line import LineConfig
from schemas.parameters import TopOfRailParameters, TransportParameters

FloatArray = npt.NDArray[np.float64]

STRICT_MARGIN = 1e-9
"""How far inside a strict bound (``gt``/``lt``) the fit stays, in ``z = ln(value)`` (-)."""

FITTABLE: dict[str, tuple[str, type[TransportParameters] | type[TopOfRailParameters]]] = {
    "transport.k_consume_mg_per_j": ("gauge_face", TransportParameters),
    "transport.s_wheel": ("gauge_face", TransportParameters),
    "transport.mu_dry": ("gauge_face", TransportParameters),
    "transport.mu_lub": ("gauge_face", TransportParameters),
    "transport.c_per_mg": ("gauge_face", TransportParameters),
    "top_of_rail.k_consume_mg_per_j": ("top_of_rail", TopOfRailParameters),
    "top_of_rail.s_wheel": ("top_of_rail", TopOfRailParameters),
    "top_of_rail.mu_fm": ("top_of_rail", TopOfRailParameters),
    "top_of_rail.mu_dry": ("top_of_rail", TopOfRailParameters),
    "top_of_rail.c_per_mg": ("top_of_rail", TopOfRailParameters),
}
"""Every parameter a calibration may fit -> (the interface whose readings inform it, its
model). The consumption, the wheel's share and the friction law's three constants of each
interface (seed 000 eq. (1) and §2; docs/model.md "Top of rail")."""


class ParameterError(ValueError):
    """A parameter name or start value a calibration cannot fit; the message says why."""


@dataclass(frozen=True)
class Bound:
    """One parameter's range in its own unit; ``strict_*``: the bound itself is excluded."""

    low: float | None
    high: float | None
    strict_low: bool
    strict_high: bool


def schema_bound(name: str) -> Bound:
    """The schema's range of a fittable parameter (``Field(ge=, gt=, le=, lt=)``)."""
    group, model = FITTABLE[name]
    field = model.model_fields[name.split(".", 1)[1]]
    low = high = None
    strict_low = strict_high = False
    for item in field.metadata:
        if isinstance(item, annotated_types.Ge):
            low = float(item.ge)  # type: ignore[arg-type]
        elif isinstance(item, annotated_types.Gt):
            low, strict_low = float(item.gt), True  # type: ignore[arg-type]
        elif isinstance(item, annotated_types.Le):
            high = float(item.le)  # type: ignore[arg-type]
        elif isinstance(item, annotated_types.Lt):
            high, strict_high = float(item.lt), True  # type: ignore[arg-type]
    return Bound(low, high, strict_low, strict_high)


def parse_names(text: str | None, interfaces: Iterable[str]) -> tuple[str, ...]:
    """The parameters to fit: ``NAME,...`` as given, else the default for the readings.

    The default is every parameter of the interfaces the readings are of (gauge-face readings
    inform ``transport.*``, top-of-rail readings ``top_of_rail.*``). An unknown name is refused
    with the list of valid ones.
    """
    if text is None or not text.strip():
        present = set(interfaces)
        return tuple(name for name, (interface, _) in FITTABLE.items() if interface in present)
    names = [part.strip() for part in text.split(",") if part.strip()]
    unknown = [name for name in names if name not in FITTABLE]
    if unknown:
        raise ParameterError(
            f"unknown parameter {unknown[0]!r}; expected names of the line config's "
            f"parameters, one or more of: {', '.join(FITTABLE)}"
        )
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise ParameterError(f"parameter {repeated[0]!r} is named twice; name each once")
    return tuple(names)


def config_value(config: LineConfig, name: str) -> float:
    """The value of a dotted parameter in a line config."""
    group, field = name.split(".", 1)
    return float(getattr(getattr(config.parameters, group), field))


def with_values(config: LineConfig, values: Mapping[str, float]) -> LineConfig:
    """``config`` with those parameters set, validated as a config (``ParameterError`` if not).

    The cross-checks of the schema hold (``mu_lub < mu_dry``, ``mu_fm < mu_dry``); a point
    that breaks one is refused with the schema's own message.
    """
    groups: dict[str, dict[str, float]] = {}
    for name, value in values.items():
        group, field = name.split(".", 1)
        groups.setdefault(group, {})[field] = float(value)
    data: dict[str, Any] = config.parameters.model_dump()
    for group, fields in groups.items():
        data[group] = {**data[group], **fields}
    try:
        parameters = type(config.parameters).model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise ParameterError(
            f"parameters {dict(values)} are not a valid parameter set: {first['msg']}"
        ) from None
    return config.model_copy(update={"parameters": parameters})


@dataclass(frozen=True)
class ParameterSpace:
    """The fitted parameters in order, and the map between their values and ``z``."""

    names: tuple[str, ...]
    start: tuple[float, ...]
    config: LineConfig
    """The config the start values are taken from (``check`` validates points against it)."""

    @classmethod
    def of(cls, config: LineConfig, names: Sequence[str]) -> "ParameterSpace":
        """The space of ``names`` starting at the config's values (which must lie inside)."""
        start = []
        for name in names:
            value = config_value(config, name)
            z_low, z_high = _log_bounds(schema_bound(name))
            if not value > 0.0 or not z_low <= math.log(value) <= z_high:
                raise ParameterError(
                    f"{name} starts at {value}, outside the range a fit can take "
                    f"({_describe(schema_bound(name))}, and above 0 for the log scale); set a "
                    "start value inside it in the line config"
                )
            start.append(value)
        return cls(tuple(names), tuple(start), config)

    def z_start(self) -> FloatArray:
        """The start point in ``z``: the origin."""
        return np.zeros(len(self.names))

    def z_bounds(self) -> tuple[FloatArray, FloatArray]:
        """Lower and upper bounds in ``z`` (``-inf`` where the schema's low bound is 0)."""
        pairs = [_log_bounds(schema_bound(name)) for name in self.names]
        shift = np.log(np.asarray(self.start, dtype=np.float64))
        return (np.array([p[0] for p in pairs]) - shift, np.array([p[1] for p in pairs]) - shift)

    def values(self, z: FloatArray) -> dict[str, float]:
        """The parameter values of a point ``z``."""
        return {
            name: float(start * math.exp(float(v)))
            for name, start, v in zip(self.names, self.start, z, strict=True)
        }

    def check(self, values: Mapping[str, float]) -> str | None:
        """Why a point is not a valid parameter set of the config (None if it is)."""
        try:
            with_values(self.config, values)
        except ParameterError as exc:
            return str(exc)
        return None


def _log_bounds(bound: Bound) -> tuple[float, float]:
    low = -math.inf if bound.low is None or bound.low <= 0.0 else math.log(bound.low)
    high = math.inf if bound.high is None else math.log(bound.high)
    if bound.strict_low and math.isfinite(low):
        low += STRICT_MARGIN
    if bound.strict_high:
        high -= STRICT_MARGIN
    return low, high


def _describe(bound: Bound) -> str:
    low = "" if bound.low is None else f"{bound.low} {'<' if bound.strict_low else '<='} "
    high = "" if bound.high is None else f" {'<' if bound.strict_high else '<='} {bound.high}"
    return f"{low}value{high}"


ORDERED_PAIRS: tuple[tuple[str, str], ...] = (
    ("transport.mu_lub", "transport.mu_dry"),
    ("top_of_rail.mu_fm", "top_of_rail.mu_dry"),
    ("transport.mu_lub", "weather.wet_mu_dry"),
)
"""The schema's cross-checks among fittable parameters (``schemas.parameters``): the first of
each pair must be below the second (``mu_lub < mu_dry``, ``mu_fm < mu_dry``, ``mu_lub <
wet_mu_dry`` where the line has a wet value)."""


def cross_checks_hold(space: ParameterSpace, z: FloatArray) -> npt.NDArray[np.bool_]:
    """Per row of ``z``, whether the schema's cross-checks hold.

    ``ParameterSpace.check``'s answer on them without validating a config per point: the
    sampler asks it at every step.
    """
    z = np.atleast_2d(z)
    ok = np.ones(len(z), dtype=bool)
    for below, above in ORDERED_PAIRS:
        if below not in space.names and above not in space.names:
            continue
        sides = []
        for name in (below, above):
            if name in space.names:
                j = space.names.index(name)
                sides.append(space.start[j] * np.exp(z[:, j]))
            else:
                value = _fixed_value(space.config, name)
                if value is None:
                    break
                sides.append(np.full(len(z), value))
        if len(sides) == 2:
            ok &= sides[0] < sides[1]
    return ok


def _fixed_value(config: LineConfig, name: str) -> float | None:
    group, field = name.split(".", 1)
    value = getattr(getattr(config.parameters, group), field)
    return None if value is None else float(value)

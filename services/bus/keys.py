"""Every key expression of a line on the bus, in one place (SPEC §5).

Below ``lubtwin/<line>/``:

- in: ``events/passage``, ``events/dispense``, ``events/weather``, ``events/measurement``
  (field readings, ``schemas.measurements``; the daemon subscribes to ``events/*``);
- out: ``friction/<track>/<rail>`` (gauge-face mu), ``lubricant/<track>/<rail>`` (grease on
  the gauge face, mg/segment), ``adhesion/<track>/<rail>`` (top-of-rail mu: the adhesion
  wheels meet in traction and braking) — the fields —, ``friction_spread/<track>/<rail>``
  (the assimilation ensemble's p10/p50/p90 of gauge-face mu, with the ensemble on),
  ``summary``, ``alarms``, ``errors``, ``acks``, ``residuals`` (a ``Residual`` per new or
  re-computed residual of a reading), ``energy`` (an ``EnergyAttributionReport`` per
  attributed energy reading);
- queryables: ``state/**`` (``state/summary``,
  ``state/friction|lubricant|adhesion/<track>/<rail>``, ``state/alarms``, ``state/residuals``,
  ``state/snapshot``)
  and ``command/**`` (``command/lubricator``);
- southbound, to a unit: ``device/<lubricator>/settings`` (``DesiredSettings``); northbound,
  its gateway's ``device/<lubricator>/reported`` (``ReportedSettings``, an input);
- the liveliness token ``daemon/<zid>`` while a daemon serves the line, ``<zid>`` its Zenoh
  session's id (clients accept answers only from that session, ``services.bus.client``);
- in day files only: ``config`` (the line config), ``inputs/raw``.

``LineKeys(line)`` names them; ``parse_field`` and ``event_kind`` read a key back.

Every id put into a key (line, track, rail, lubricator, zid) must be one chunk: non-empty,
without ``/`` and without the key-expression wildcards and specials ``*``, ``$``, ``?``,
``#`` — an id ``*`` would make a command or a device setting a topic for every unit.
``check_chunk`` refuses one with ``KeyChunkError`` (a ``ValueError``) naming it.
"""

from dataclasses import dataclass
from typing import Literal

PREFIX = "lubtwin"
"""The first chunk of every key expression of the twin."""

EVENT_KINDS = ("passage", "dispense", "weather", "measurement")
"""The event kinds published below ``events/``."""

Quantity = Literal["mu", "lubricant_mg", "adhesion_mu"]
QUANTITIES: tuple[Quantity, ...] = ("mu", "lubricant_mg", "adhesion_mu")
"""The field quantities published per rail: gauge-face friction coefficient (-), gauge-face
lubricant (mg/segment), top-of-rail friction coefficient (adhesion, -)."""
QUANTITY_OF_WORD: dict[str, Quantity] = {
    "friction": "mu", "lubricant": "lubricant_mg", "adhesion": "adhesion_mu",
}
"""The key chunk of a field (``friction``, ``lubricant``, ``adhesion``) -> its quantity."""
WORD_OF_QUANTITY: dict[Quantity, str] = {q: w for w, q in QUANTITY_OF_WORD.items()}
SPREAD_WORD = "friction_spread"
"""The key chunk of the ensemble's spread of gauge-face mu (``FieldMeta`` quantity
``mu_spread``: p10, p50, p90 one after the other; only with the ensemble on)."""
ADHESION_SPREAD_WORD = "adhesion_spread"
"""The key chunk of the ensemble's spread of top-of-rail mu (``FieldMeta`` quantity
``adhesion_spread``: p10, p50, p90 one after the other; with the members' top of rail on)."""

NOT_IN_CHUNK = "/*$?#"
"""Characters an id put into a key may not hold: the separator and the key-expression
wildcards (``*``, ``**``, ``$*``) and reserved characters (``?``, ``#``)."""


class KeyChunkError(ValueError):
    """An id cannot be one chunk of a key expression; the message says which and why."""


def check_chunk(value: str, what: str) -> str:
    """``value`` if it can be one chunk of a key expression, else ``KeyChunkError``.

    ``what`` names the id in the message (``"line id"``, ``"lubricator id"``).
    """
    if not isinstance(value, str) or not value:
        raise KeyChunkError(f"the {what} {value!r} must be a non-empty string")
    bad = sorted({c for c in value if c in NOT_IN_CHUNK})
    if bad:
        raise KeyChunkError(
            f"the {what} {value!r} holds {' '.join(repr(c) for c in bad)}: an id in a bus key "
            f"must be one chunk without any of {' '.join(NOT_IN_CHUNK)} (a wildcard would "
            "reach every key it matches)"
        )
    return value


def line_prefix(line: str) -> str:
    """``lubtwin/<line>/``: what every key of ``line`` starts with."""
    return f"{PREFIX}/{line}/"


def check_concrete_key(key: str, what: str) -> str:
    """``key`` if every chunk is concrete (``check_chunk``), else ``KeyChunkError``.

    For keys read from outside, such as a day file's topics: a wildcard topic would put
    one message on every key it matches.
    """
    for chunk in key.split("/"):
        try:
            check_chunk(chunk, "chunk")
        except KeyChunkError:
            raise KeyChunkError(
                f"the {what} {key!r} is not a concrete key: each chunk between '/' must be "
                f"non-empty and hold none of {' '.join(NOT_IN_CHUNK[1:])}"
            ) from None
    return key


@dataclass(frozen=True)
class FieldKey:
    """A field key read back: which quantity of which rail."""

    quantity: Quantity
    track: str
    rail: str


@dataclass(frozen=True)
class LineKeys:
    """The key expressions of one line (module docs)."""

    line: str

    def __post_init__(self) -> None:
        check_chunk(self.line, "line id")

    @property
    def root(self) -> str:
        """``lubtwin/<line>``: the line's namespace, as messages name it."""
        return self.below()

    @property
    def prefix(self) -> str:
        """``lubtwin/<line>/``."""
        return line_prefix(self.line)

    def below(self, *parts: str) -> str:
        """``lubtwin/<line>/<parts joined by />``."""
        return "/".join((PREFIX, self.line, *parts))

    def resolve(self, key: str) -> str:
        """``key`` if it is absolute (starts with ``lubtwin/``), else below this line."""
        return key if key.startswith(f"{PREFIX}/") else self.prefix + key.lstrip("/")

    def relative(self, key: str) -> str | None:
        """The part of ``key`` below this line's prefix, None if it is not below it."""
        return key.removeprefix(self.prefix) if key.startswith(self.prefix) else None

    # ----- inputs ------------------------------------------------------------------------
    def event(self, kind: str) -> str:
        """``events/<kind>``: where events of ``kind`` are published."""
        return self.below("events", check_chunk(kind, "event kind"))

    @property
    def events(self) -> str:
        """``events/*``: every event kind (one subscription keeps their arrival order)."""
        return self.below("events", "*")

    def event_kind(self, key: str) -> str | None:
        """The ``<kind>`` of a key ``events/<kind>`` of this line, None for any other key."""
        rest = self.relative(key)
        if rest is None or not rest.startswith("events/"):
            return None
        return rest.removeprefix("events/")

    # ----- outputs -----------------------------------------------------------------------
    def field(self, quantity: Quantity, track: str, rail: str) -> str:
        """``friction|lubricant|adhesion/<track>/<rail>``: a rail's published field."""
        return self.below(WORD_OF_QUANTITY[quantity], *_rail_chunks(track, rail))

    def fields(self, quantity: Quantity) -> str:
        """``friction/**``, ``lubricant/**`` or ``adhesion/**``: a quantity of every rail."""
        return self.below(WORD_OF_QUANTITY[quantity], "**")

    def spread(self, track: str, rail: str) -> str:
        """``friction_spread/<track>/<rail>``: the ensemble's p10/p50/p90 of a rail's mu."""
        return self.below(SPREAD_WORD, *_rail_chunks(track, rail))

    def adhesion_spread(self, track: str, rail: str) -> str:
        """``adhesion_spread/<track>/<rail>``: the ensemble's p10/p50/p90 of adhesion mu."""
        return self.below(ADHESION_SPREAD_WORD, *_rail_chunks(track, rail))

    def parse_field(self, key: str) -> FieldKey | None:
        """The rail and quantity of a published field key of this line, else None."""
        rest = self.relative(key)
        parts = [] if rest is None else rest.split("/")
        if len(parts) != 3 or parts[0] not in QUANTITY_OF_WORD:
            return None
        return FieldKey(QUANTITY_OF_WORD[parts[0]], parts[1], parts[2])

    @property
    def summary(self) -> str:
        """``summary``: the line summary, after every batch that changed the state."""
        return self.below("summary")

    @property
    def alarms(self) -> str:
        """``alarms``: an ``AlarmMessage`` each time an alarm is raised or cleared."""
        return self.below("alarms")

    @property
    def errors(self) -> str:
        """``errors``: an ``ErrorReport`` per refused message."""
        return self.below("errors")

    @property
    def acks(self) -> str:
        """``acks``: an ``Ack`` per accepted or duplicate event."""
        return self.below("acks")

    @property
    def residuals(self) -> str:
        """``residuals``: a ``Residual`` per new or re-computed residual of a field reading."""
        return self.below("residuals")

    @property
    def energy(self) -> str:
        """``energy``: an ``EnergyAttributionReport`` per new or re-computed energy attribution."""
        return self.below("energy")

    # ----- queryables --------------------------------------------------------------------
    @property
    def state(self) -> str:
        """``state/**``: the daemon's state queryable."""
        return self.below("state", "**")

    @property
    def state_summary(self) -> str:
        """``state/summary``: the line summary now."""
        return self.below("state", "summary")

    @property
    def state_snapshot(self) -> str:
        """``state/snapshot``: the exact state (``TwinHandler.snapshot()`` bytes)."""
        return self.below("state", "snapshot")

    @property
    def state_alarms(self) -> str:
        """``state/alarms``: the alarms active now (``AlarmState``)."""
        return self.below("state", "alarms")

    @property
    def state_residuals(self) -> str:
        """``state/residuals``: the newest residuals and the per-curve aggregates now."""
        return self.below("state", "residuals")

    def state_field(self, quantity: Quantity, track: str, rail: str) -> str:
        """``state/friction|lubricant|adhesion/<track>/<rail>``: a rail's field now."""
        return self.below("state", WORD_OF_QUANTITY[quantity], *_rail_chunks(track, rail))

    def state_spread(self, track: str, rail: str) -> str:
        """``state/friction_spread/<track>/<rail>``: the ensemble's p10/p50/p90 of mu now."""
        return self.below("state", SPREAD_WORD, *_rail_chunks(track, rail))

    def state_adhesion_spread(self, track: str, rail: str) -> str:
        """``state/adhesion_spread/<track>/<rail>``: the ensemble's spread of adhesion mu now."""
        return self.below("state", ADHESION_SPREAD_WORD, *_rail_chunks(track, rail))

    def state_fields(self, track: str, rail: str) -> str:
        """``state/*/<track>/<rail>``: every field of a rail now."""
        return self.below("state", "*", *_rail_chunks(track, rail))

    @property
    def commands(self) -> str:
        """``command/**``: the daemon's command queryable."""
        return self.below("command", "**")

    @property
    def command_lubricator(self) -> str:
        """``command/lubricator``: change a lubricator's settings (``LubricatorCommand``)."""
        return self.below("command", "lubricator")

    # ----- devices: desired settings down, reported settings up ----------------------------
    def device_settings(self, lubricator: str) -> str:
        """``device/<lubricator>/settings``: the desired settings sent to a unit."""
        return self.below("device", check_chunk(lubricator, "lubricator id"), "settings")

    @property
    def devices_settings(self) -> str:
        """``device/*/settings``: the desired settings of every unit (what a gateway hears)."""
        return self.below("device", "*", "settings")

    def device_reported(self, lubricator: str) -> str:
        """``device/<lubricator>/reported``: what a unit's gateway reports it applied."""
        return self.below("device", check_chunk(lubricator, "lubricator id"), "reported")

    @property
    def devices_reported(self) -> str:
        """``device/*/reported``: every unit's reports (what the daemon subscribes to)."""
        return self.below("device", "*", "reported")

    def device_of(self, key: str, leaf: str) -> str | None:
        """The ``<lubricator>`` of a key ``device/<lubricator>/<leaf>`` of this line, else None."""
        parts = (self.relative(key) or "").split("/")
        if len(parts) != 3 or parts[0] != "device" or parts[2] != leaf or not parts[1]:
            return None
        return parts[1]

    # ----- presence and day files ----------------------------------------------------------
    def daemon_token(self, zid: str) -> str:
        """``daemon/<zid>``: the liveliness token of the daemon whose session is ``zid``."""
        return self.below("daemon", check_chunk(zid, "Zenoh session id"))

    @property
    def daemons(self) -> str:
        """``daemon/*``: every daemon token of the line (one, unless two daemons claim it)."""
        return self.below("daemon", "*")

    def token_zid(self, key: str) -> str | None:
        """The ``<zid>`` of a token key ``daemon/<zid>`` of this line, else None."""
        parts = (self.relative(key) or "").split("/")
        if len(parts) != 2 or parts[0] != "daemon" or not parts[1]:
            return None
        return parts[1]

    @property
    def config(self) -> str:
        """``config``: the line config a day file starts with."""
        return self.below("config")

    @property
    def raw_inputs(self) -> str:
        """``inputs/raw``: day-file channel of inputs that were not JSON objects."""
        return self.below("inputs", "raw")


def _rail_chunks(track: str, rail: str) -> tuple[str, str]:
    return check_chunk(track, "track id"), check_chunk(rail, "rail")


def rename(key: str, source: str, target: str) -> str:
    """``key`` moved from line ``source`` to line ``target``; other keys unchanged."""
    rest = LineKeys(source).relative(key)
    return key if rest is None else LineKeys(target).below(rest)

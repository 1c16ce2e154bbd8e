"""Replays of a recorded (or generated) day: offline into a fresh twin, or onto the bus.

SPEC §5 "Replays and the live twin", "One handler, three drivers". Opening a day file and
choosing what of it is replayed: ``day``; override files (what-if on a recorded day):
``overrides``; the offline run: ``offline``; what it writes: ``outputs``; onto the bus:
``bus``.

**Onto the bus** (``bus.replay_to_bus``): the selected inputs are published on
``lubtwin/<line>/events/<kind>`` (``line`` the file's or ``as_line``, so a replay can run
beside the live twin against a daemon started ``--as-line NAME --from-mcap FILE``), from one
session with ``CongestionControl.BLOCK``, with their recorded spacing (``log_time``) divided
by ``speed``, or as fast as the twin keeps up (``speed=None``). Every input gets exactly one
answer from the daemon — an ack (``duplicate: true`` for an id it already held) or an error
report — and at most ``max_in_flight`` inputs wait for theirs. Before sending, the twin's
state is queried: one that already holds every event of the selection is not sent it again
(unless ``force``), and the report says how many it held. Recorded commands carry no key:
they are sent (as ``command/lubricator`` queries) only with a key given, else skipped.
"""

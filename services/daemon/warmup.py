"""Warming a daemon up before it says it is ready: the first passages cost what later ones do.

``warm_up`` compiles the model's kernels and fills the contact cache (what the API and the
replay workers need). ``warm_up_daemon`` also runs what a daemon does with each passage, on
a throwaway handler of the same line (its ensemble members included): a day of traffic's
first passages of each track with their controllers' dispenses, the track and line
summaries, the fields and the ensemble's spread encoded as they are published, and a
snapshot captured and encoded. Before it, the first two passages after a start took
80-140 ms (numba dispatch of the members' kernels, first use of the summaries', codecs' and
snapshot's code), where later ones take 2-10 ms (``benchmarks/daemon.py``).
"""

import datetime as dt
import tempfile
from pathlib import Path

from services.bus.codec import encode_field, encode_spread, json_bytes
from services.bus.keys import QUANTITIES, LineKeys
from services.core.handler import TwinHandler
from services.core.inputs import dispense_event, event_json, passage_event
from services.core.state_codec import capture_handler
from services.core.summaries import line_summary, track_summary
from services.log.writer import McapDayLog
from twin.controllers import apply_with_controllers, controller_dispenses
from twin.events import Passage
from twin.line_model import LineModel
from twin.model import TwinModel
from twin.traffic import passages_for_day

WARM_UP_DAY = dt.date(2026, 1, 5)
"""The (arbitrary) service day whose first passages warm the daemon up; nothing is kept."""
WARM_UP_PASSAGES_PER_TRACK = 2
"""Passages per track run through the throwaway handler: the second is the steady one."""


def warm_up(line: LineModel) -> None:
    """Compile the kernel and fill the contact cache (every run's consists, once)."""
    model = TwinModel(line)
    for run in line.config.traffic.runs:
        for consist in run.consists:
            passage = Passage("warm-up", run.track, consist, "warm-up", 0, 0, run.direction)
            model.apply_passage(passage, controller_dispenses(model, passage))


def warm_up_daemon(line: LineModel, *, day_log: bool = True) -> None:
    """``warm_up``, then a daemon's whole passage path on a throwaway handler of ``line``.

    ``day_log``: through a throwaway MCAP day log too (in a temporary directory, removed):
    its writer, compression and channel schemas (made once, ``schema_bytes``) were 90 ms of
    the first input and 46 ms of the first passage's fields.
    """
    warm_up(line)
    handler = TwinHandler(TwinModel(line))
    planned = warm_up_passages(line)
    controlled = apply_with_controllers(TwinModel(line), planned)
    name, keys = line.config.id, LineKeys(line.config.id)
    with tempfile.TemporaryDirectory(prefix="lubtwin-warm-up-") as folder:
        log = McapDayLog(Path(folder), line.config, handler, recover=False) if day_log else None
        try:
            for passage, dispenses in controlled:
                for dispense in dispenses:
                    event = dispense_event(dispense)
                    if log is not None:
                        log.log_input("dispense", keys.event("dispense"), event_json(event),
                                      dispense.time_ns)
                    handler.handle(event)
                arrived = passage_event(passage)
                if log is not None:
                    log.log_input("passage", keys.event("passage"), event_json(arrived),
                                  passage.exit_time_ns)
                outputs = handler.handle(arrived)
                for update in outputs.fields:
                    for quantity in QUANTITIES:
                        payload, attachment = encode_field(update, name, quantity, line.dx_m)
                        if log is not None:
                            log.log_output(keys.field(quantity, update.track, update.rail),
                                           payload, attachment, update.event_time_ns)
            summaries = {track: track_summary(handler, track) for track in line.geometry}
            summary = json_bytes(line_summary(handler, summaries, None))
            if log is not None:
                log.log_output(keys.summary, summary)
            for track in line.geometry:
                for update in handler.current_fields(track):
                    if update.mu_spread is not None:
                        payload, attachment = encode_spread(update, name, line.dx_m)
                        if log is not None:
                            log.log_output(keys.spread(track, update.rail), payload, attachment,
                                           update.event_time_ns)
        finally:
            if log is not None:
                log.close()
    capture_handler(handler).to_bytes()


def warm_up_passages(line: LineModel) -> list[Passage]:
    """The first ``WARM_UP_PASSAGES_PER_TRACK`` passages of each track on ``WARM_UP_DAY``."""
    taken: dict[str, int] = {}
    chosen = []
    for passage in passages_for_day(line, WARM_UP_DAY):
        if taken.get(passage.track, 0) < WARM_UP_PASSAGES_PER_TRACK:
            taken[passage.track] = taken.get(passage.track, 0) + 1
            chosen.append(passage)
    return chosen

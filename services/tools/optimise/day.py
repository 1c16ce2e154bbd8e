"""A recorded day as an optimisation horizon: its passages and the state it starts from.

The day file's passage inputs (``services.log``), parsed as the twin parses them, drive the
search; the file's start snapshot is the state (an empty twin if it has none). The recorded
dispenses are not used: every evaluation fires the lubricators by the settings it tries.
"""

from pathlib import Path

from services.core.inputs import InputError, parse_event, passage_of
from services.tools.optimise.problem import MAX_PASSAGES, OptimiseError
from services.tools.replay.day import ReplayError, open_day, start_handler
from services.tools.whatif.runs import StateCopy
from twin.events import Passage
from twin.line_model import LineModel


def day_horizon(path: Path, line: LineModel) -> tuple[tuple[Passage, ...], StateCopy]:
    """The passages of a day file and the state it starts from (``OptimiseError`` if unusable)."""
    try:
        day = open_day(path)
        handler = start_handler(day, line)
    except ReplayError as exc:
        raise OptimiseError(str(exc)) from None
    passages = []
    for record in day.inputs():
        if record.kind != "passage" or record.raw:
            continue
        try:
            event = parse_event("passage", record.payload)
        except InputError:
            continue  # the twin refused it live too
        passage = passage_of(event)  # type: ignore[arg-type]
        if passage.track in line.geometry:
            passages.append(passage)
        if len(passages) > MAX_PASSAGES:
            raise OptimiseError(
                f"day file {path} holds more than {MAX_PASSAGES} passages; expected one day"
            )
    if not passages:
        raise OptimiseError(f"day file {path} holds no passage of line {line.id}")
    return tuple(passages), StateCopy(handler.seq, handler.watermark_ns, handler.snapshot())

"""Lubricator health: reported shots against what each lubricator is set to do."""

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

from twin.controllers import lubricator_dispenses
from twin.events import Dispense, Passage
from twin.model import TwinModel


@dataclass
class LubricatorHealth:
    """Reported shots against what the lubricator is set to do, over recent trains.

    One entry per passage: (passage event id, expected g, reported g); a re-applied passage
    replaces its entry.
    """

    trains: deque[tuple[str, float, float]]

    def record(self, passage_id: str, expected_g: float, reported_g: float) -> None:
        """Record (or correct) one passage's figures."""
        for k, (pid, _, _) in enumerate(self.trains):
            if pid == passage_id:
                self.trains[k] = (passage_id, expected_g, reported_g)
                return
        self.trains.append((passage_id, expected_g, reported_g))


def expected_grease_g(model: TwinModel, passage: Passage) -> dict[str, float]:
    """Grease each lubricator of the passage's track is set to give it (g), before it is applied."""
    contact = model.passage_contact(passage)
    expected = {}
    for lub_id, lub in model.settings.items():
        if lub.track != passage.track:
            continue
        shots = lubricator_dispenses(lub, passage, model.trains_seen[lub_id], contact, float("inf"))
        expected[lub_id] = sum(d.mass_g for d in shots)
    return expected


class LineHealth:
    """Health of every lubricator of a line over its last ``window_trains`` passages."""

    def __init__(self, lubricators: Iterable[str], window_trains: int, tolerance: float) -> None:
        self.tolerance = tolerance
        self.lubricators = {lub: LubricatorHealth(deque(maxlen=window_trains)) for lub in lubricators}
        self.reported_reservoir: set[str] = set()  # lubricators that report their level

    def record_passage(
        self, passage_id: str, expected_g: dict[str, float], dispenses: list[Dispense]
    ) -> None:
        """Record a passage's shots (``dispenses``) against ``expected_grease_g`` of it."""
        reported: dict[str, float] = {}
        for dispense in dispenses:
            reported[dispense.lubricator] = reported.get(dispense.lubricator, 0.0) + dispense.mass_g
        for lub_id, grams in expected_g.items():
            self.lubricators[lub_id].record(passage_id, grams, reported.get(lub_id, 0.0))

    def report(self, model: TwinModel) -> dict[str, dict[str, object]]:
        """Per lubricator: reservoir level, low-level alert, shots against settings."""
        report: dict[str, dict[str, object]] = {}
        for lub_id, lub in model.settings.items():
            level_kg = model.reservoir_g[lub_id] / 1000.0
            health = self.lubricators[lub_id]
            expected = float(sum(e for _, e, _ in health.trains))
            reported = float(sum(r for _, _, r in health.trains))
            if not lub.enabled:
                flag = "disabled"
            elif not health.trains:
                flag = "no trains yet"
            elif expected > 0.0 and reported == 0.0:
                flag = "no shots reported (empty, stuck or not reporting)"
            elif abs(reported - expected) > self.tolerance * max(expected, 1e-9):
                flag = "shots differ from settings"
            else:
                flag = "ok"
            report[lub_id] = {
                "reservoir_kg": level_kg,
                "reservoir_source": "reported" if lub_id in self.reported_reservoir else "modelled",
                "low_level": level_kg < lub.reservoir.low_level_kg,
                "expected_g": expected,
                "reported_g": reported,
                "trains": len(health.trains),
                "status": flag,
            }
        return report

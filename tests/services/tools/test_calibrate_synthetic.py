"""Synthetic tribometer campaigns for the calibration tests and benchmark, and their check.

``synthetic_campaign`` makes readings from a twin run with known parameters by a path of its
own, not the calibration's: for every reading time an offline replay (``replay_offline``, a
``Selection`` ending just after that time) of the bundled day under the true parameters, and
mu read by hand from the published field (``TwinModel.mu_field``) at the segment holding the
chainage. The day's config is run with rail ageing off (``rail_ageing_time_constant_h:
null``), so the field at the last event before a reading is the field at the reading's time
(with ageing on, a prediction ages copies of the rails to the reading's time, which a plain
field read does not do). The test here checks the calibration's own prediction
(``Problem.predict``: the handler fed the day with the readings merged in) against it, bit
for bit.
"""

import csv
import datetime as dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from schemas.line import LineConfig
from schemas.loading import load_line
from services.tools.calibrate.problem import Problem, ProblemSpec
from services.tools.calibrate.readings import read_readings
from services.tools.calibrate.space import with_values
from services.tools.replay.day import Selection, open_day
from services.tools.replay.offline import replay_offline
from twin.line_model import LineModel

ROOT = Path(__file__).resolve().parents[3]
DEMO_DAY = ROOT / "configs" / "days" / "demo-2026-12-14.mcap"
WALK_M = 300.0
"""How far downstream of a lubricator the synthetic readings are taken (m)."""
COLUMNS = ("time", "track", "rail", "chainage_m", "interface", "mu", "sigma", "instrument")


@dataclass(frozen=True)
class Campaign:
    """A synthetic campaign: the CSV, the config file to run on, the noise-free truth."""

    csv_path: Path
    config_path: Path
    config: LineConfig
    true_mu: list[float]


def demo_config_without_ageing(out: Path) -> Path:
    """The bundled day's config with rail ageing off, as a line config file."""
    data = open_day(DEMO_DAY).config().model_dump(mode="json")
    data["parameters"]["transport"]["rail_ageing_time_constant_h"] = None
    path = out / "demo-no-ageing.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def lubricator_walks(line: LineModel) -> list[tuple[str, str, np.ndarray]]:
    """Per flange lubricator and rail it greases: the flange-contact segments of its walk.

    A field team walks a curve from its lubricator: the segments in flange contact within
    ``WALK_M`` downstream of it (the track's running direction, in which its trains run).
    """
    walks = []
    for lub in line.lubricators.values():
        if lub.kind != "flange":
            continue
        geometry = line.geometry[lub.track]
        first = geometry.segment_of(lub.chainage_m)
        end = min(geometry.n_segments, first + int(WALK_M / line.dx_m))
        for rail in lub.rails:
            contact = np.concatenate(
                [np.arange(a, b) for a, b in line.contact_spans(lub.track, rail)]
            )
            segments = contact[(contact >= first) & (contact < end)]
            if len(segments):
                walks.append((lub.track, rail, segments))
    return walks


def synthetic_campaign(
    out: Path, truth: dict[str, float], times: list[tuple[int, int]], per_time: int,
    sigma: float, seed: int,
) -> Campaign:
    """Gauge-face readings on the lubricators' walks (``lubricator_walks``) at local ``times``.

    Positions are drawn (seeded) from the walks; the measured mu is the true field plus normal
    noise of ``sigma``.
    """
    config_path = demo_config_without_ageing(out)
    config = load_line(config_path)
    true_config = with_values(config, truth)
    line = LineModel(config)
    zone = config.traffic.zone
    rng = np.random.default_rng(seed)
    day = open_day(DEMO_DAY)
    walks = lubricator_walks(line)
    rows, true_mu = [], []
    for k, (hour, minute) in enumerate(times):
        # odd microseconds: no reading shares its time with an event of the day
        moment = dt.datetime(2026, 12, 14, hour, minute, 17, 123_457 + k, tzinfo=zone)
        time_ns = int(moment.timestamp()) * 1_000_000_000 + moment.microsecond * 1000
        run = replay_offline(day, config=true_config, selection=Selection(end_ns=time_ns + 1))
        for _ in range(per_time):
            track, rail, segments = walks[int(rng.integers(len(walks)))]
            segment = int(rng.choice(segments))
            mu = float(run.handler.model.mu_field(track, rail)[segment])
            measured = float(np.clip(mu + rng.normal(0.0, sigma), 0.01, 1.5))
            true_mu.append(mu)
            rows.append({
                "time": moment.isoformat(), "track": track, "rail": rail,
                "chainage_m": f"{(segment + 0.5) * line.dx_m:.2f}", "interface": "gauge_face",
                "mu": repr(measured), "sigma": repr(sigma), "instrument": "hand_tribometer",
            })
    csv_path = out / "readings.csv"
    with csv_path.open("w", encoding="utf-8", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    return Campaign(csv_path, config_path, config, true_mu)


def test_the_calibration_predicts_each_reading_as_the_field_at_its_time(tmp_path: Path) -> None:
    truth = {"transport.k_consume_mg_per_j": 0.0045, "transport.s_wheel": 0.6}
    campaign = synthetic_campaign(tmp_path, truth, [(5, 10), (5, 50)], 6, 1e-9, seed=3)
    readings = read_readings(campaign.csv_path, LineModel(campaign.config)).friction
    problem = Problem(ProblemSpec((DEMO_DAY,), campaign.config, tuple(readings)))
    # other parameters first: they give other predictions, and fill the shared contact cache
    assert problem.predict({"transport.s_wheel": 0.75}).tolist() != campaign.true_mu
    assert problem.predict(truth).tolist() == campaign.true_mu
    assert len(set(campaign.true_mu)) > 3  # not all dry or saturated: the check means something


def test_a_day_cut_after_its_last_reading_predicts_as_the_whole_day(tmp_path: Path) -> None:
    """The calibration stops a day at its last reading: the whole day, fed to a handler of its
    own with the readings sent in their time order, gives the same residuals."""
    from services.core.inputs import parse_event
    from services.tools.replay.day import start_handler

    truth = {"transport.k_consume_mg_per_j": 0.0045, "transport.s_wheel": 0.6}
    campaign = synthetic_campaign(tmp_path, truth, [(5, 40), (6, 0)], 5, 0.01, seed=5)
    readings = read_readings(campaign.csv_path, LineModel(campaign.config)).friction
    problem = Problem(ProblemSpec((DEMO_DAY,), campaign.config, tuple(readings)))
    day = open_day(DEMO_DAY)
    handler = start_handler(day, LineModel(with_values(campaign.config, truth)))
    waiting = sorted(readings, key=lambda r: r.time_ns)
    for record in day.inputs():
        while waiting and waiting[0].time_ns < record.event_time_ns:
            handler.handle(waiting.pop(0))
        handler.handle(parse_event(record.kind, record.payload))
    kept = handler.residuals.residuals
    assert [kept[r.event_id].predicted for r in readings] == problem.predict(truth).tolist()


def test_a_day_files_own_recorded_readings_are_not_fed(tmp_path: Path) -> None:
    """A daemon's log holds the readings it took (events/measurement): the calibration fits
    those of its readings file only, so a recorded copy of one is not a duplicate of it."""
    from services.log.day_file import write_day_file
    from services.log.records import InputRecord

    truth = {"transport.s_wheel": 0.6}
    campaign = synthetic_campaign(tmp_path, truth, [(5, 40)], 4, 0.01, seed=9)
    readings = read_readings(campaign.csv_path, LineModel(campaign.config)).friction
    day = open_day(DEMO_DAY)
    recorded = readings[0]
    records = [r for r in day.inputs() if r.event_time_ns < recorded.time_ns + 600 * 10**9]
    at = next(k for k, r in enumerate(records) if r.event_time_ns > recorded.time_ns)
    records.insert(at, InputRecord(
        "measurement", "lubtwin/demo/events/measurement", recorded.model_dump_json().encode(),
        recorded.time_ns, recorded.time_ns,
    ))
    logged = tmp_path / "logged.mcap"
    write_day_file(logged, day.config(), records, snapshot=day.snapshot)
    assert sum(r.kind == "measurement" for r in open_day(logged).inputs()) == 1
    from_log = Problem(ProblemSpec((logged,), campaign.config, tuple(readings)))
    bundled = Problem(ProblemSpec((DEMO_DAY,), campaign.config, tuple(readings)))
    assert from_log.predict(truth).tolist() == bundled.predict(truth).tolist()

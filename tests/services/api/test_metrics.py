"""``/metrics`` of a daemon in this process, fed over real Zenoh on loopback.

The exposition text is parsed with ``prometheus_client``'s parser (not ours); the event
histograms are checked against clocks read around the sending, the lubricator gauges against
what was sent, the curve gauges against the field the API serves.
"""

import datetime as dt
import time
from collections.abc import Iterator
from pathlib import Path

import httpx2
import numpy as np
import pytest
import zenoh
from prometheus_client.parser import text_string_to_metric_families

from schemas.loading import load_line
from services.api import ApiServer, LocalSource, MemorySource, create_app
from services.api.prometheus import LAG_BUCKETS_S
from services.core.handler import TwinHandler
from services.core.inputs import dispense_event, passage_event
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from tests.services.zenoh_util import Collector, client_config, free_port, listen_settings, wait_for
from twin.controllers import controller_dispenses
from twin.line_model import LineModel
from twin.model import TwinModel
from twin.traffic import passages_for_day

DAY = dt.date(2026, 12, 14)
Labels = tuple[tuple[str, str], ...]


def parse(text: str) -> dict[str, dict[Labels, float]]:
    """Every sample of the exposition, by sample name and sorted labels (strict parser)."""
    samples: dict[str, dict[Labels, float]] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            labels = tuple(sorted(sample.labels.items()))
            assert labels not in samples.setdefault(sample.name, {}), f"{sample.name}{labels} twice"
            samples[sample.name][labels] = sample.value
    return samples


def one(samples: dict[str, dict[Labels, float]], name: str, **labels: str) -> float:
    return samples[name][tuple(sorted(labels.items()))]


@pytest.fixture
def twin(tmp_path: Path) -> Iterator[tuple[Daemon, ApiServer, int]]:
    port = free_port()
    daemon = Daemon(DaemonSettings(state_dir=tmp_path / "state", zenoh=listen_settings(port)),
                    [load_line("demo")])
    server = ApiServer(create_app(LocalSource(daemon), open_source=False), "127.0.0.1", free_port())
    server.start()
    try:
        daemon.start()
        yield daemon, server, port
    finally:
        server.stop()
        if daemon.session is not None:
            daemon.stop()
        else:
            daemon.journal.close()


def test_metrics_measure_events_lubricators_and_curves(
    twin: tuple[Daemon, ApiServer, int], demo_line: LineModel
) -> None:
    daemon, server, port = twin
    model = TwinModel(demo_line)
    groups = []
    for passage in passages_for_day(demo_line, DAY)[:12]:
        dispenses = controller_dispenses(model, passage)
        model.apply_passage(passage, dispenses)
        groups.append((passage, dispenses))
    stuck = next(d.lubricator for _, ds in groups for d in ds)  # a unit that reports no shots
    groups = [(p, [d for d in ds if d.lubricator != stuck]) for p, ds in groups]
    passages = [p for p, _ in groups]
    dispenses = [d for _, ds in groups for d in ds]
    assert dispenses, "some of the first trains are lubricated"
    block = zenoh.CongestionControl.BLOCK
    with zenoh.open(client_config(port)) as session:
        acks, errors = Collector(), Collector()
        session.declare_subscriber("lubtwin/demo/acks", acks)
        session.declare_subscriber("lubtwin/demo/errors", errors)
        time.sleep(0.3)
        sent_ns = time.time_ns()
        for passage, ds in groups:
            for d in ds:
                session.put("lubtwin/demo/events/dispense", dispense_event(d).model_dump_json(),
                            congestion_control=block)
            session.put("lubtwin/demo/events/passage", passage_event(passage).model_dump_json(),
                        congestion_control=block)
        session.put("lubtwin/demo/events/passage", b'{"event_id": "broken"', congestion_control=block)
        wait_for(lambda: acks.count() >= len(passages) + len(dispenses), what="the acks")
        wait_for(lambda: errors.count() >= 1, what="the refusal")
        done_ns = time.time_ns()

    with httpx2.Client(base_url=server.url, timeout=10.0) as http:
        response = http.get("/metrics")
        assert response.headers["content-type"].startswith("text/plain; version=0.0.4")
        samples = parse(response.text)
        window_s = (done_ns - sent_ns) / 1e9

        # handling latency: one observation per message, each within the sending window
        for kind, sent in (("passage", passages), ("dispense", dispenses)):
            count = one(samples, "lubtwin_event_handling_seconds_count",
                        line="demo", kind=kind, outcome="applied")
            assert count == len(sent)
            total = one(samples, "lubtwin_event_handling_seconds_sum",
                        line="demo", kind=kind, outcome="applied")
            assert 0.0 < total <= len(sent) * window_s
            inf = one(samples, "lubtwin_event_handling_seconds_bucket",
                      line="demo", kind=kind, outcome="applied", le="+Inf")
            assert inf == count
        assert one(samples, "lubtwin_event_handling_seconds_count",
                   line="demo", kind="passage", outcome="refused") == 1

        # ingest lag: arrival minus event time, bounded by the clocks read around the sending
        for kind, times in (("passage", [p.exit_time_ns for p in passages]),
                            ("dispense", [d.time_ns for d in dispenses])):
            total = one(samples, "lubtwin_event_ingest_lag_seconds_sum", line="demo", kind=kind)
            assert sum(sent_ns - t for t in times) / 1e9 <= total <= sum(done_ns - t for t in times) / 1e9
            assert one(samples, "lubtwin_event_ingest_lag_seconds_count",
                       line="demo", kind=kind) == len(times)
            for bound in LAG_BUCKETS_S:  # the buckets hold the lags as the clocks bound them
                below = one(samples, "lubtwin_event_ingest_lag_seconds_bucket",
                            line="demo", kind=kind, le=repr(bound))
                surely = sum((done_ns - t) / 1e9 <= bound for t in times)
                maybe = sum((sent_ns - t) / 1e9 <= bound for t in times)
                assert surely <= below <= maybe
        assert not any(dict(k)["kind"] == "passage" and "refused" in k
                       for k in samples["lubtwin_event_ingest_lag_seconds_count"])

        # lubricators: the reservoir is what it held less what was dispensed
        assert len(samples["lubtwin_lubricator_reservoir_kg"]) == len(demo_line.lubricators) == 30
        healthy_seen = 0
        for lub_id, lub in demo_line.lubricators.items():
            initial = lub.reservoir.initial_kg
            start_kg = lub.reservoir.capacity_kg if initial is None else initial
            used_g = sum(d.mass_g for d in dispenses if d.lubricator == lub_id)
            reservoir = one(samples, "lubtwin_lubricator_reservoir_kg", line="demo", lubricator=lub_id)
            assert reservoir == pytest.approx(start_kg - used_g / 1000.0, abs=1e-9)
            reported = one(samples, "lubtwin_lubricator_reported_grams", line="demo", lubricator=lub_id)
            assert reported == pytest.approx(used_g, abs=1e-9)
            low = start_kg - used_g / 1000.0 < lub.reservoir.low_level_kg
            assert one(samples, "lubtwin_lubricator_low_level", line="demo", lubricator=lub_id) == low
            trains = one(samples, "lubtwin_lubricator_trains_compared", line="demo", lubricator=lub_id)
            healthy = one(samples, "lubtwin_lubricator_healthy", line="demo", lubricator=lub_id)
            expected = one(samples, "lubtwin_lubricator_expected_grams", line="demo", lubricator=lub_id)
            # the other units dispense exactly what their settings say: healthy once trains came
            if lub_id == stuck:
                assert trains >= 1 and expected > 0.0 and reported == 0.0 and healthy == 0
            elif trains and lub.enabled and not low:
                assert expected == pytest.approx(reported) and healthy == 1
                healthy_seen += 1
            else:
                assert healthy == 0

        assert healthy_seen >= 1

        # curves: min and mean of the served field over the curve's outer rail
        seen = 0
        for track in {p.track for p in passages}:
            for curve in demo_line.curves(track):
                field = http.get(f"/v1/lines/demo/state/fields/{track}/{curve.outer_rail}",
                                 params={"quantity": "mu"}).json()
                mu = np.asarray(field["mu"])[curve.first_segment:curve.end_segment]
                labels = {"line": "demo", "track": track, "curve": curve.id}
                assert one(samples, "lubtwin_curve_mu_min", **labels) == pytest.approx(mu.min(), abs=2e-6)
                assert one(samples, "lubtwin_curve_mu_mean", **labels) == pytest.approx(mu.mean(), abs=2e-6)
                seen += 1
        assert seen >= 20 and min(samples["lubtwin_curve_mu_min"].values()) < 0.3  # grease laid


def test_without_the_daemon_in_process_the_event_histograms_are_absent(demo_line: LineModel) -> None:
    # a source without the daemon's timing hook (as over Zenoh): gauges yes, latencies no
    app = create_app(MemorySource({"demo": TwinHandler(TwinModel(demo_line))}))
    server = ApiServer(app, "127.0.0.1", 0).start()
    try:
        with httpx2.Client(base_url=server.url, timeout=10.0) as http:
            samples = parse(http.get("/metrics").text)
    finally:
        server.stop()
    assert "lubtwin_event_handling_seconds_count" not in samples
    assert len(samples["lubtwin_lubricator_reservoir_kg"]) == len(demo_line.lubricators)
    assert "lubtwin_lubricator_healthy" in samples and "lubtwin_ready" in samples

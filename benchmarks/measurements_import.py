"""``lubtwin measurements import --publish`` throughput: readings per second into a daemon.

A daemon of the demo line in this process (empty state, temporary directory, real Zenoh on
loopback), ``--readings`` gauge-face readings on T1's curve C4 a second apart ending a minute
ago, published with ``--max-in-flight`` unanswered; prints the wall time until every ack and
every residual came back.
"""

import argparse
import datetime as dt
import tempfile
import time
from pathlib import Path

import zenoh

from schemas.loading import load_line
from services.bus.ports import free_loopback_port
from services.bus.settings import ZenohSettings
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from services.tools.measurements_file import read_measurement_rows
from services.tools.measurements_publish import publish_readings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--readings", type=int, default=2000)
    parser.add_argument("--max-in-flight", type=int, nargs="+", default=[1, 32])
    args = parser.parse_args()
    for in_flight in args.max_in_flight:
        with tempfile.TemporaryDirectory() as tmp:
            port = free_loopback_port()
            listen = ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
            daemon = Daemon(DaemonSettings(state_dir=Path(tmp) / "state", zenoh=listen,
                                           mcap_log=False), [load_line("demo")])
            daemon.start()
            try:
                start = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=args.readings + 60)
                path = Path(tmp) / "campaign.csv"
                with path.open("w") as out:
                    out.write("time,track,rail,chainage_m,interface,mu,sigma,instrument\n")
                    for i in range(args.readings):
                        at = (start + dt.timedelta(seconds=i)).isoformat()
                        out.write(f"{at},T1,right,{690 + i % 320},gauge_face,0.2,0.02,hand_tribometer\n")
                readings = read_measurement_rows(path)
                connect = ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
                with zenoh.open(connect.zenoh_config()) as session:
                    began = time.perf_counter()
                    report = publish_readings(session, "demo", readings, max_in_flight=in_flight,
                                              residual_wait_s=30.0)
                    seconds = time.perf_counter() - began
                assert report.complete and len(report.residuals) == args.readings, report.lines()[:3]
                print(f"{args.readings} readings, max in flight {in_flight:3d}: {seconds:6.2f} s "
                      f"({args.readings / seconds:,.0f} readings/s, acks and residuals)")
            finally:
                daemon.stop()


if __name__ == "__main__":
    main()

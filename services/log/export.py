"""A day file as tables for analysts: inputs, acks, errors, summaries, alarms, residuals (and fields).

``export_day(path, out_dir, fmt)`` writes one table per kind, ``<out_dir>/<stem>.<table>.<fmt>``
(``stem`` the file's name without ``.mcap``), one row per message in file order:

- ``inputs``: every input, on its own channel or on ``inputs/raw``;
- ``acks``, ``errors``, ``summaries``, ``alarms``, ``residuals``: the outputs of those kinds
  (alarms raised and cleared, ``schemas.alarms.AlarmMessage``; residuals of field readings,
  ``schemas.measurements.Residual``: a row each time one is computed or re-computed);
- ``fields`` (only with ``fields=True``; large: a row per segment and sample): ``topic``,
  ``quantity`` (``mu``, ``lubricant_mg``, ``adhesion_mu``), ``track``, ``rail``, ``seq``,
  ``segment``, ``chainage_m`` (the segment's start,
  ``first_chainage_m + segment * segment_length_m``), ``value`` (float32 as written: mu, or
  lubricant on the rail in mg, or top-of-rail mu), ``event_time_ns``, ``wall_time_ns``.

Columns of the other tables:

- ``index``: position of the row's message among the file's messages of its table (0, 1, ...);
- ``topic``: the key it arrived on or was published on (a raw input: the key it came on);
- ``event_time_ns``: its event time (ns UTC; ``services.log``, "Timeline"), ``wall_time_ns``:
  when it arrived or was logged (wall clock);
- inputs also ``kind`` (passage, dispense, command, ...), ``raw`` (true: not valid for its
  channel, kept on ``inputs/raw``), ``reason`` (why, for a raw one) and ``payload`` (the
  payload as UTF-8 text; bytes that are not UTF-8 as ``base64:<...>``);
- then every top-level field of the JSON messages of the table, by name, sorted (inputs:
  ``event_id``, ``exit_time_ns``, ``track``, ``lubricator``, ``mass_g``, ...; acks:
  ``event_id``, ``kind``, ``seq``, ``duplicate``; errors: ``line``, ``reason``, ``payload``,
  ...; summaries: ``line``, ``seq``, ``watermark_ns``, ...): numbers and text as they are,
  lists and objects as JSON text, absent as null. A field named like a fixed column is
  prefixed ``msg_`` (an error's ``topic``, where the bad input came: ``msg_topic``).

``channels`` (``fnmatch`` patterns on topics) keeps only the rows of matching topics.
Parquet is written with pyarrow; CSV with pyarrow's writer (UTF-8, a header row, null as an
empty field).
"""

import base64
import fnmatch
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq

from services.log.channels import strict_json_object
from services.log.errors import McapLogError
from services.log.reader import read_day

Format = Literal["parquet", "csv"]
FORMATS: tuple[Format, ...] = ("parquet", "csv")
TABLES = ("inputs", "acks", "errors", "summaries", "alarms", "residuals")
"""The tables always written (``fields`` on request)."""
_OUTPUT_TABLE = {
    "ack": "acks", "error": "errors", "summary": "summaries", "alarm": "alarms",
    "residual": "residuals",
}
_FIXED = ("index", "topic", "event_time_ns", "wall_time_ns", "kind", "raw", "reason", "payload")
_FIXED_OUTPUT = _FIXED[:4]


def export_day(
    path: Path,
    out_dir: Path,
    fmt: Format = "parquet",
    *,
    channels: Sequence[str] = (),
    fields: bool = False,
) -> dict[str, Path]:
    """Write the tables of a finished day file into ``out_dir``; the paths by table name."""
    if fmt not in FORMATS:
        raise McapLogError(f"unknown export format {fmt!r}: give one of {', '.join(FORMATS)}")
    day = read_day(Path(path))

    def wanted(topic: str) -> bool:
        return not channels or any(fnmatch.fnmatchcase(topic, p) for p in channels)

    rows: dict[str, list[dict[str, Any]]] = {name: [] for name in TABLES}
    for record in day.inputs():
        if not wanted(record.topic):
            continue
        body = None if record.raw else _json_object(record.payload)
        rows["inputs"].append({
            "topic": record.topic, "event_time_ns": record.event_time_ns,
            "wall_time_ns": record.receive_time_ns, "kind": record.kind,
            "raw": record.raw, "reason": record.raw_reason, "payload": _text(record.payload),
            **_prefixed(body or {}, _FIXED),
        })
    for output in day.outputs():
        table = _OUTPUT_TABLE.get(output.kind)
        if table is None or not wanted(output.topic):
            continue
        body = _json_object(output.payload) or {}
        rows[table].append({
            "topic": output.topic, "event_time_ns": output.event_time_ns,
            "wall_time_ns": output.wall_time_ns, **_prefixed(body, _FIXED_OUTPUT),
        })
    tables = {name: _table(rows[name], input_table=name == "inputs") for name in TABLES}
    if fields:
        tables["fields"] = _fields_table(day.path, wanted)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = Path(path).name.removesuffix(".mcap")
    written: dict[str, Path] = {}
    for name, table in tables.items():
        target = out_dir / f"{stem}.{name}.{fmt}"
        if fmt == "parquet":
            pq.write_table(table, target)
        else:
            pa_csv.write_csv(table, target)
        written[name] = target
    return written


def _prefixed(body: dict[str, Any], fixed: Sequence[str]) -> dict[str, Any]:
    return {f"msg_{k}" if k in fixed else k: v for k, v in body.items()}


def _json_object(payload: bytes) -> dict[str, Any] | None:
    return strict_json_object(payload)[0]


def _text(payload: bytes) -> str:
    try:
        return payload.decode("utf-8")
    except UnicodeDecodeError:
        return "base64:" + base64.b64encode(payload).decode("ascii")


def _cell(value: Any) -> Any:
    if isinstance(value, dict | list):
        return json.dumps(value, separators=(",", ":"), allow_nan=False)
    return value


def _table(rows: list[dict[str, Any]], *, input_table: bool) -> pa.Table:
    fixed = list(_FIXED if input_table else _FIXED_OUTPUT)
    extra: set[str] = set()
    for row in rows:
        extra.update(k for k in row if k not in fixed)
    names = fixed + sorted(extra)
    columns: dict[str, list[Any]] = {name: [] for name in names}
    for index, row in enumerate(rows):
        row = {**row, "index": index}
        for name in names:
            columns[name].append(_cell(row.get(name)))
    arrays = []
    for name in names:
        try:
            arrays.append(pa.array(columns[name]))
        except (pa.ArrowInvalid, pa.ArrowTypeError, OverflowError):  # mixed types: as text
            arrays.append(pa.array([None if v is None else str(v) for v in columns[name]]))
    return pa.table(arrays, names=names)


def _fields_table(path: Path, wanted: Callable[[str], bool]) -> pa.Table:
    parts: dict[str, list[Any]] = {n: [] for n in (
        "topic", "quantity", "track", "rail", "seq", "event_time_ns", "wall_time_ns")}
    segments: list[npt.NDArray[Any]] = []
    chainages: list[npt.NDArray[Any]] = []
    values: list[npt.NDArray[Any]] = []
    for sample in read_day(path).fields():
        if not wanted(sample.topic):
            continue
        meta, n = sample.meta, sample.values.shape[0]
        for name, value in (("topic", sample.topic), ("quantity", meta.quantity),
                            ("track", meta.track), ("rail", meta.rail), ("seq", meta.seq),
                            ("event_time_ns", meta.event_time_ns),
                            ("wall_time_ns", sample.wall_time_ns)):
            parts[name].extend([value] * n)
        index = np.arange(n, dtype=np.int64)
        segments.append(index)
        chainages.append(meta.first_chainage_m + index * meta.segment_length_m)
        values.append(sample.values)

    def joined(arrays: list[npt.NDArray[Any]], dtype: str) -> npt.NDArray[Any]:
        return np.concatenate(arrays) if arrays else np.zeros(0, dtype=dtype)
    columns = {name: pa.array(v) for name, v in parts.items()}
    columns["segment"] = pa.array(joined(segments, "int64"))
    columns["chainage_m"] = pa.array(joined(chainages, "float64"))
    columns["value"] = pa.array(joined(values, "float32"))
    order = ["topic", "quantity", "track", "rail", "seq", "segment", "chainage_m", "value",
             "event_time_ns", "wall_time_ns"]
    return pa.table([columns[n] for n in order], names=order)

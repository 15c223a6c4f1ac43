"""What ``labd export`` writes: the MCAP file, its Foxglove messages and the 3D topics.

``labd/cli/_export.py`` registers the command and imports this module only when a run is
exported: foxglove-sdk, mcap and the model are not loaded by ``labd --version``.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import types
import typing
from datetime import datetime
from functools import cache
from pathlib import Path
from typing import Any

from foxglove.messages import FrameTransforms, Log, LogLevel, SceneUpdate, Timestamp
from mcap.writer import CompressionType, Writer

from labd.cli._foxglove_scene import RobotScene
from labd.model import Chain, DisturbanceKind
from labd.profiles import Profile, load_profile
from labd.runs import Snapshot, read_events, read_samples

TICK_TOPIC = "/labd/tick"
EVENT_TOPIC = "/labd/events"
TF_TOPIC = "/labd/tf"
SCENE_TOPIC = "/labd/scene"
_ARRAYS = ("pressures_bar", "voltages_v", "measured_pressures_bar")
_LOG_LEVELS = {"fault": LogLevel.Error, "estop": LogLevel.Error, "overrun": LogLevel.Warning}


@cache
def _field_kinds() -> dict[str, str]:
    """Each Snapshot field's kind of cell: ``text``, ``integer``, ``boolean`` or ``number``.

    The recorder writes one column (or a group of columns) per Snapshot field, so the
    field's type is the column's: a field added to the record needs nothing here.
    """
    hints = typing.get_type_hints(Snapshot)
    return {field.name: _kind(hints[field.name]) for field in dataclasses.fields(Snapshot)}


def _kind(hint: Any) -> str:
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        return _kind(args[0]) if len(args) == 1 else "number"
    if typing.get_origin(hint) in (tuple, dict):  # triples, u_terms, q: numbers per column
        return _kind(args[0]) if args else "number"
    if isinstance(hint, type) and issubclass(hint, str | enum.Enum):
        return "text"
    if hint is bool:
        return "boolean"
    if hint is int:
        return "integer"
    return "number"


def _column_kind(name: str) -> str:
    """The kind of a CSV column: its Snapshot field's (``q3`` is field ``q``).

    A column no field accounts for (a record from another labd version) is ``unknown``.
    """
    field = name.partition(".")[0]
    if field not in _field_kinds() and field[:1] == "q" and field[1:].isdigit():
        field = "q"
    return _field_kinds().get(field, "unknown")


def _cell(name: str, text: str) -> Any:
    kind = _column_kind(name)
    if kind == "text":
        return text or None
    if text == "":
        return None
    if kind == "boolean":
        return text in ("1", "True")
    if kind == "integer":
        return int(text)
    try:
        value = float(text)
    except ValueError:
        if kind == "unknown":
            return text
        raise ValueError(f"column {name!r}: {text!r} is not a number") from None
    return value if math.isfinite(value) else None


def tick_message(row: dict[str, str]) -> dict[str, Any]:
    """A CSV row as the nested message: ``pressures_bar.0`` -> ``pressures_bar[0]``, ..."""
    message: dict[str, Any] = {}
    for name, text in row.items():
        value = _cell(name, text)
        group, dot, part = name.partition(".")
        if not dot:
            message[name] = value
        elif group in _ARRAYS:
            array = message.setdefault(group, [None, None, None])
            array[int(part)] = value
        else:
            message.setdefault(group, {})[part] = value
    return message


_JSON_TYPES = {
    "text": {"type": ["string", "null"]},
    "integer": {"type": ["integer", "null"]},
    "boolean": {"type": ["boolean", "null"]},
    "number": {"type": ["number", "null"]},
    "unknown": {"type": ["number", "string", "null"]},
}


def tick_schema(header: list[str]) -> dict[str, Any]:
    """The JSON Schema of :func:`tick_message` for a run's columns."""
    properties: dict[str, Any] = {}
    for name in header:
        group, dot, part = name.partition(".")
        cell = dict(_JSON_TYPES[_column_kind(name)])
        if not dot:
            properties[name] = cell
        elif group in _ARRAYS:
            properties[group] = {"type": "array", "items": cell, "minItems": 3, "maxItems": 3}
        else:
            properties.setdefault(group, {"type": "object", "properties": {}})
            properties[group]["properties"][part] = cell
    return {"title": "labd.Tick", "type": "object", "properties": properties}


def _ns(seconds: float) -> int:
    return max(0, round(seconds * 1e9))


def _stamp(ns: int) -> Timestamp:
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _scene_for(metadata: dict[str, Any], profile: Profile | None) -> RobotScene:
    if profile is None:
        name = metadata.get("profile")
        if not isinstance(name, str):
            raise ValueError("the run's metadata names no profile: give --profile")
        try:
            profile = load_profile(name)
        except (OSError, ValueError) as exc:
            raise ValueError(f"the run's profile {name!r}: {exc} (give --profile)") from exc
    chain = Chain.of_plant(profile.plant)
    # As the 3D view: on a bench only the tip is measured; its estimate is read as a tip mass.
    assumed: DisturbanceKind = "none" if profile.tier == "sim" else "tip_force"
    return RobotScene(chain, assumed)


def export_mcap(run_dir: Path, out: Path, *, profile: Profile | None = None) -> int:
    """Write ``run_dir`` as MCAP to ``out``; returns the number of ticks written.

    ``profile`` gives the chain of the 3D topics (default: the run's profile, by name).
    """
    metadata = json.loads((run_dir / "metadata.json").read_text())
    scene = _scene_for(metadata, profile)
    header, rows = read_samples(run_dir)
    events = read_events(run_dir)
    started = datetime.fromisoformat(metadata["started_at"]).timestamp()
    # Daemon time -> wall clock: an event's (t, wall) pair if there is one, else the run's
    # start at its first tick.
    timed = [e for e in events if e.get("wall") and isinstance(e.get("t"), int | float)]
    if timed:
        offset = datetime.fromisoformat(timed[0]["wall"]).timestamp() - timed[0]["t"]
    else:
        offset = started - (float(rows[0]["t"]) if rows else 0.0)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="", library="labd")
        tick_schema_id = writer.register_schema(
            "labd.Tick", "jsonschema", json.dumps(tick_schema(header)).encode())
        ticks = writer.register_channel(TICK_TOPIC, "json", tick_schema_id)
        log, tf, scene_channel = (
            writer.register_channel(topic, "protobuf", writer.register_schema(
                schema.name, schema.encoding, schema.data))
            for topic, schema in ((EVENT_TOPIC, Log.get_schema()),
                                  (TF_TOPIC, FrameTransforms.get_schema()),
                                  (SCENE_TOPIC, SceneUpdate.get_schema())))
        for sequence, row in enumerate(rows):
            when = _ns(offset + float(row["t"]))
            message = tick_message(row)
            data = json.dumps(message, allow_nan=False).encode()
            writer.add_message(ticks, log_time=when, publish_time=when, data=data,
                               sequence=sequence)
            transforms, update = scene.messages(message, _stamp(when))
            writer.add_message(tf, log_time=when, publish_time=when,
                               data=transforms.encode(), sequence=sequence)
            writer.add_message(scene_channel, log_time=when, publish_time=when,
                               data=update.encode(), sequence=sequence)
        for sequence, event in enumerate(events):
            t = event.get("t")
            when = _ns(offset + t) if isinstance(t, int | float) else _ns(started)
            detail = json.dumps(event.get("detail", {}), sort_keys=True)
            entry = Log(
                timestamp=_stamp(when),
                level=_LOG_LEVELS.get(str(event.get("kind", "")), LogLevel.Info),
                message=f"{event.get('kind')}: {detail}",
                name=str(event.get("client") or "labd"), file="events.jsonl", line=sequence)
            writer.add_message(log, log_time=when, publish_time=when, data=entry.encode(),
                               sequence=sequence)
        flat = {key: value if isinstance(value, str) else json.dumps(value)
                for key, value in metadata.items()}
        writer.add_metadata("labd.run", flat)
        created = _ns(started)
        attachments = [run_dir / "metadata.json", run_dir / "exit.json",
                       *sorted((run_dir / "figures").glob("*.png"))]
        for path in attachments:
            if path.is_file():
                media = "image/png" if path.suffix == ".png" else "application/json"
                writer.add_attachment(create_time=created, log_time=created,
                                      name=path.relative_to(run_dir).as_posix(),
                                      media_type=media, data=path.read_bytes())
        writer.finish()  # type: ignore[no-untyped-call]
    return len(rows)

"""What a recording's channels carry: topic names, the jsonschemas, and the JSON bodies.

The topics and schemas themselves are listed in `mission_io.recorder`'s docstring.
"""

from __future__ import annotations

import base64
import functools
import json
import math
from importlib import resources
from typing import Any, Mapping

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

__all__ = [
    "BAD_DATA_SCHEMA",
    "BAD_DATA_TOPIC",
    "GENERIC_EVENT_SCHEMA",
    "GEOJSON_SCHEMA",
    "INTEGER_RANGES",
    "LOCATION_FIX_SCHEMA",
    "MAP_AREA_TOPIC",
    "PLAN_PATHS_TOPIC",
    "UNKNOWN_SCHEMA",
    "location_topic",
    "mavlink_message_schema",
    "mavlink_topic",
    "schema_data",
]

LOCATION_FIX_SCHEMA = "foxglove.LocationFix"
GEOJSON_SCHEMA = "foxglove.GeoJSON"
MAP_AREA_TOPIC = "/map/area"
PLAN_PATHS_TOPIC = "/plan/paths"
BAD_DATA_TOPIC = "/mavlink/unknown/BAD_DATA"
BAD_DATA_SCHEMA = "mavlink.BAD_DATA"
UNKNOWN_SCHEMA = "mavlink.UNKNOWN"
GENERIC_EVENT_SCHEMA = "decsmu.Event"
_DIRECTIONS = frozenset(("rx", "tx"))
# SETUP_SIGNING (MAVLink 2 only): 10 header bytes, then initial_timestamp (8), target system and
# component (1 + 1), then the 32-byte key.
_SETUP_SIGNING_KEY_AT = 20
_SEPARATORS = (",", ":")
_MAGIC_V1 = 0xFE
_MAGIC_V2 = 0xFD

INTEGER_RANGES = {
    "int8_t": (-(2**7), 2**7 - 1),
    "uint8_t": (0, 2**8 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
    "uint64_t": (0, 2**64 - 1),
}
_ENVELOPE_PROPERTIES: dict[str, Any] = {
    "_direction": {"enum": ["rx", "tx"], "description": "rx: received by this process, tx: sent"},
    "_link": {"type": "string", "description": "name of the link the frame went over"},
    "_raw_base64": {
        "type": "string",
        "contentEncoding": "base64",
        "description": "the exact MAVLink frame bytes",
    },
}
_ENVELOPE_KEYS = list(_ENVELOPE_PROPERTIES)


def mavlink_topic(sysid: int, compid: int, msgname: str) -> str:
    """Topic of a MAVLink frame from source ``sysid``/``compid``, e.g. ``/mavlink/1/1/HEARTBEAT``."""
    return f"/mavlink/{sysid}/{compid}/{msgname}"


def location_topic(sysid: int) -> str:
    """Topic of a vehicle's ``foxglove.LocationFix`` channel, e.g. ``/vehicle/1/location``."""
    return f"/vehicle/{sysid}/location"


def _field_schema(fieldtype: str, array_length: int, units: str, enum: str) -> dict[str, Any]:
    notes = [f"{fieldtype}[{array_length}]" if array_length else fieldtype]
    if units:
        notes.append(f"units {units}")
    if enum:
        notes.append(f"enum {enum}")
    description = "; ".join(notes)
    if fieldtype == "char":
        return {"type": "string", "description": description}
    if fieldtype in INTEGER_RANGES:
        low, high = INTEGER_RANGES[fieldtype]
        item: dict[str, Any] = {"type": "integer", "minimum": low, "maximum": high}
    else:
        item = {"type": ["number", "null"]}
    if not array_length:
        return {**item, "description": description}
    return {
        "type": "array",
        "items": item,
        "minItems": array_length,
        "maxItems": array_length,
        "description": description,
    }


def mavlink_message_schema(message_class: type[mavlink2.MAVLink_message]) -> dict[str, Any]:
    """The jsonschema of the recorded JSON body of one pymavlink message class."""
    units = getattr(message_class, "fieldunits_by_name", {})
    enums = getattr(message_class, "fieldenums_by_name", {})
    # pymavlink lists array_lengths in wire order (ordered_fieldnames), fieldtypes in fieldnames order.
    array_lengths = dict(zip(message_class.ordered_fieldnames, message_class.array_lengths))
    properties: dict[str, Any] = {}
    for name, fieldtype in zip(message_class.fieldnames, message_class.fieldtypes):
        properties[name] = _field_schema(fieldtype, array_lengths[name], units.get(name, ""), enums.get(name, ""))
    properties.update(_ENVELOPE_PROPERTIES)
    doc = " ".join((message_class.__doc__ or "").split())
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"mavlink.{message_class.msgname}",
        "description": f"MAVLink {message_class.msgname} (id {message_class.id}). {doc}".strip(),
        "type": "object",
        "properties": properties,
        "required": [*message_class.fieldnames, *_ENVELOPE_KEYS],
        "additionalProperties": False,
    }


def _raw_frame_schema(name: str, extra: dict[str, Any]) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": name,
        "type": "object",
        "properties": {**extra, **_ENVELOPE_PROPERTIES},
        "required": [*extra, *_ENVELOPE_KEYS],
        "additionalProperties": False,
    }


_BAD_DATA_JSON_SCHEMA = _raw_frame_schema(
    BAD_DATA_SCHEMA, {"reason": {"type": "string", "description": "why pymavlink rejected the bytes"}}
)
_UNKNOWN_JSON_SCHEMA = _raw_frame_schema(
    UNKNOWN_SCHEMA, {"msgid": {"type": "integer", "minimum": 0, "description": "MAVLink message id"}}
)


def _event_schema(name: str) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": name, "type": "object"}


def _vendored_schema(filename: str) -> bytes:
    return resources.files("mission_io").joinpath("schemas", filename).read_bytes()


@functools.lru_cache(maxsize=256)
def _schema_data_cached(name: str) -> bytes:
    if name == LOCATION_FIX_SCHEMA:
        return _vendored_schema("LocationFix.json")
    if name == GEOJSON_SCHEMA:
        return _vendored_schema("GeoJSON.json")
    return json.dumps(_event_schema(name), indent=1).encode()


def schema_data(name: str, schema: Mapping[str, Any] | None = None) -> bytes:
    """The jsonschema a channel of schema ``name`` carries in the log (Foxglove's own for
    ``foxglove.LocationFix`` and ``foxglove.GeoJSON``, a permissive object schema for events)."""
    if schema is not None and name not in (LOCATION_FIX_SCHEMA, GEOJSON_SCHEMA):
        return json.dumps(schema, indent=1).encode()
    return _schema_data_cached(name)


def _finite(value: Any) -> Any:
    """``value`` with every NaN/inf float replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _finite(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(item) for item in value]
    return value


def _json_default(value: Any) -> Any:
    if isinstance(value, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(value)).decode("ascii")
    if hasattr(value, "tolist"):  # numpy arrays and scalars from the planner
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


_STRICT_ENCODER = json.JSONEncoder(separators=_SEPARATORS, allow_nan=False, default=_json_default)
_LENIENT_ENCODER = json.JSONEncoder(separators=_SEPARATORS, default=_json_default)


def _dumps(body: Any) -> bytes:
    try:
        text = _STRICT_ENCODER.encode(body)
    except ValueError:  # a NaN or inf somewhere: rare, so the fast path stays strict
        text = _STRICT_ENCODER.encode(_finite(json.loads(_LENIENT_ENCODER.encode(body))))
    return text.encode("utf-8")


def _source_ids(msg: mavlink2.MAVLink_message, raw: bytes) -> tuple[int, int]:
    header = msg.get_header()
    if header.msgId >= 0:
        return header.srcSystem, header.srcComponent
    if len(raw) >= 7 and raw[0] == _MAGIC_V2:
        return raw[5], raw[6]
    if len(raw) >= 5 and raw[0] == _MAGIC_V1:
        return raw[3], raw[4]
    return 0, 0


def _unknown_msgid(raw: bytes) -> int:
    if len(raw) >= 10 and raw[0] == _MAGIC_V2:
        return int.from_bytes(raw[7:10], "little")
    if len(raw) >= 6 and raw[0] == _MAGIC_V1:
        return raw[5]
    return 0

"""The bus messages: JSON documents with a ``schema`` field, validated on both ends.

The JSON Schemas live in ``service/schemas/`` (package data) and are documented in
``docs/messages.md``. Any plain Zenoh subscriber can read the messages; this module
is what harvestd's own nodes use to encode, decode and validate them.
"""

from __future__ import annotations

import json
import math
from functools import cache
from importlib import resources
from typing import Any

import jsonschema

SCHEMAS = {
    "harvestd.targets/1": "targets.schema.json",
    "harvestd.status/1": "status.schema.json",
    "harvestd.arm_event/1": "arm_event.schema.json",
    "harvestd.arm_state/1": "arm_state.schema.json",
}

ENCODING = "application/json"


class MessageError(ValueError):
    """A message that is not valid JSON or does not follow its schema."""


@cache
def schema(name: str) -> dict[str, Any]:
    """The JSON Schema of message type ``name`` (e.g. ``"harvestd.targets/1"``)."""
    if name not in SCHEMAS:
        raise MessageError(f"unknown message schema {name!r} (known: {', '.join(SCHEMAS)})")
    text = resources.files("service").joinpath("schemas", SCHEMAS[name]).read_text()
    return json.loads(text)


NUMBER = {"type": "number"}


def _fast_items(base):
    """jsonschema's ``items`` keyword with a shortcut for arrays of plain numbers (the
    messages' points, vectors and poses: most of a targets message), which it would
    otherwise check one element at a time, a validator for each. Only a list whose
    elements are all ``int`` / ``float`` (not ``bool``) against exactly ``{"type":
    "number"}`` takes it; anything else, and every error, goes to the keyword itself."""

    def items(validator, items, instance, schema):
        if items == NUMBER and type(instance) is list and all(type(v) in (float, int) for v in instance):
            return
        yield from base(validator, items, instance, schema)

    return items


#: a leaf schema's keywords :func:`_plainly_valid` knows; a schema with any other is no leaf
_LEAF_KEYS = frozenset(
    ("type", "minimum", "maximum", "minLength", "enum", "const", "minItems", "maxItems", "items")
    + ("description", "title")
)
_PLAIN_TYPES = {
    "string": (str,),
    "integer": (int,),
    "number": (int, float),
    "boolean": (bool,),
    "array": (list,),
    "object": (dict,),
}


def _plainly_valid(value: Any, s: Any) -> bool:
    """True only when ``value`` certainly satisfies the leaf schema ``s`` (one built of
    :data:`_LEAF_KEYS`, a single ``type``, string ``enum`` / ``const`` values, ``items``
    only as ``{"type": "number"}``). False means "ask jsonschema", never "invalid":
    the test is stricter than the schema (``bool`` is no number, ``1.0`` no integer
    here), so it can only send a valid value the long way, not pass an invalid one."""
    if not isinstance(s, dict) or not s.keys() <= _LEAF_KEYS:
        return False
    kind = s.get("type")
    if kind is not None and (not isinstance(kind, str) or type(value) not in _PLAIN_TYPES.get(kind, ())):
        return False
    if "minimum" in s or "maximum" in s:
        if type(value) not in (int, float):
            return False
        if ("minimum" in s and not value >= s["minimum"]) or ("maximum" in s and not value <= s["maximum"]):
            return False
    if "minLength" in s and not (type(value) is str and len(value) >= s["minLength"]):
        return False
    if "enum" in s and not (type(value) is str and value in s["enum"]):
        return False
    if "const" in s and not (type(value) is str and value == s["const"]):
        return False
    if s.keys() & {"minItems", "maxItems", "items"}:
        if type(value) is not list:
            return False
        if len(value) < s.get("minItems", 0) or len(value) > s.get("maxItems", len(value)):
            return False
        if "items" in s and not (s["items"] == NUMBER and all(type(v) in (float, int) for v in value)):
            return False
    return True


def _fast_properties(base):
    """jsonschema's ``properties`` keyword without a validator for each property whose
    value :func:`_plainly_valid` passes against a leaf schema (most of a targets
    message's fields); the rest, and so every error, go to the keyword itself."""

    def properties(validator, properties, instance, schema):
        if type(instance) is dict:
            properties = {
                k: sub
                for k, sub in properties.items()
                if k in instance and not _plainly_valid(instance[k], sub)
            }
            if not properties:
                return
        yield from base(validator, properties, instance, schema)

    return properties


@cache
def _validator(name: str) -> jsonschema.protocols.Validator:
    s = schema(name)
    cls = jsonschema.validators.validator_for(s)
    cls.check_schema(s)
    keywords = {
        "items": _fast_items(cls.VALIDATORS["items"]),
        "properties": _fast_properties(cls.VALIDATORS["properties"]),
    }
    return jsonschema.validators.extend(cls, keywords)(s)


def validate(msg: Any, expected: str | None = None) -> dict[str, Any]:
    """Check ``msg`` against the schema it names (and that it is ``expected``)."""
    if not isinstance(msg, dict):
        raise MessageError(f"message must be a JSON object, got {type(msg).__name__}")
    name = msg.get("schema")
    if expected is not None and name != expected:
        raise MessageError(f"schema: expected {expected!r}, got {name!r}")
    if name not in SCHEMAS:
        raise MessageError(f"schema: unknown message schema {name!r}")
    err = jsonschema.exceptions.best_match(_validator(name).iter_errors(msg))
    if err is not None:
        where = "/".join(str(p) for p in err.absolute_path) or "(root)"
        raise MessageError(f"{where}: {err.message}")
    return msg


def _non_finite(value: Any, path: str = "") -> str | None:
    """The path of the first NaN or infinity in ``value`` (None: there is none)."""
    if isinstance(value, float) and not math.isfinite(value):
        return path or "(root)"
    if isinstance(value, dict):
        items: Any = value.items()
    elif isinstance(value, (list, tuple)):
        items = enumerate(value)
    else:
        return None
    for k, v in items:
        found = _non_finite(v, f"{path}/{k}" if path else str(k))
        if found is not None:
            return found
    return None


def encode(msg: dict[str, Any]) -> bytes:
    """Validate and serialise ``msg`` as compact UTF-8 JSON; a NaN or an infinity (the
    schema takes them for numbers, JSON has none) is a ``MessageError`` naming where."""
    validate(msg)
    try:
        return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:
        where = _non_finite(msg)
        if where is None:
            raise
        raise MessageError(f"{where}: not a number JSON can carry (NaN or infinity)") from None


def decode(payload: bytes | bytearray | memoryview, expected: str | None = None) -> dict[str, Any]:
    """Parse and validate a payload; ``MessageError`` says what is wrong with it."""
    try:
        msg = json.loads(bytes(payload))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise MessageError(f"not valid JSON: {e}") from None
    return validate(msg, expected)

"""The bus messages: JSON documents with a ``schema`` field, validated on both ends.

The JSON Schemas live in ``service/schemas/`` (package data) and are documented in
``docs/messages.md``. Any plain Zenoh subscriber can read the messages; this module
is what harvestd's own nodes use to encode, decode and validate them.
"""

from __future__ import annotations

import json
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


@cache
def _validator(name: str) -> jsonschema.protocols.Validator:
    s = schema(name)
    cls = jsonschema.validators.validator_for(s)
    cls.check_schema(s)
    fast = jsonschema.validators.extend(cls, {"items": _fast_items(cls.VALIDATORS["items"])})
    return fast(s)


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


def encode(msg: dict[str, Any]) -> bytes:
    """Validate and serialise ``msg`` as compact UTF-8 JSON."""
    validate(msg)
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


def decode(payload: bytes | bytearray | memoryview, expected: str | None = None) -> dict[str, Any]:
    """Parse and validate a payload; ``MessageError`` says what is wrong with it."""
    try:
        msg = json.loads(bytes(payload))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise MessageError(f"not valid JSON: {e}") from None
    return validate(msg, expected)

"""The bus messages: JSON documents with a ``schema`` field, validated on both ends.

The JSON Schemas live in ``service/schemas/`` (package data) and are documented in
``docs/messages.md``. Any plain Zenoh subscriber can read the messages; this module
is what harvestd's own nodes use to encode, decode and validate them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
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
    if not isinstance(name, str) or name not in SCHEMAS:  # a list there is no key at all
        raise MessageError(f"unknown message schema {name!r} (known: {', '.join(SCHEMAS)})")
    text = resources.files("service").joinpath("schemas", SCHEMAS[name]).read_text()
    return json.loads(text)


#: an expression true when ``{v}`` is of each JSON Schema type, as jsonschema's draft
#: 2020-12 checker sees it (``bool`` is no number; an integral float is an integer)
_TYPE_EXPR = {
    "null": "{v} is None",
    "boolean": "type({v}) is bool",
    "string": "isinstance({v}, str)",
    "object": "isinstance({v}, dict)",
    "array": "isinstance({v}, list)",
    "number": "(isinstance({v}, (int, float)) and not isinstance({v}, bool))",
    "integer": "((isinstance({v}, int) and not isinstance({v}, bool))"
    " or (isinstance({v}, float) and {v}.is_integer()))",
}
#: keywords that say nothing of validity
_ANNOTATIONS = frozenset(("description", "title", "$schema", "$id", "$defs"))


class _Unsupported(Exception):
    """A schema keyword (or a form of one) :class:`_CheckWriter` does not compile."""


class _CheckWriter:
    """Writes the Python source of a function ``check(v) -> bool`` that is True
    exactly when ``v`` is valid against a schema, for the keywords and forms the
    message schemas use (``_Unsupported`` for any other: the caller then leaves the
    schema to jsonschema). Each keyword applies as in draft 2020-12 (``minimum`` to
    numbers only, ``required`` to objects only, ``items`` to arrays only, ...);
    tests/test_messages.py holds it to jsonschema's answer on many valid and invalid
    messages. It says only valid or not: on False the caller asks jsonschema, for
    its error message."""

    def __init__(self, root: dict[str, Any]) -> None:
        self.root = root
        self.consts: dict[str, Any] = {}
        self.functions: list[str] = []
        self._n = 0

    def _name(self, prefix: str) -> str:
        self._n += 1
        return f"{prefix}{self._n}"

    def function(self, s: Any) -> str:
        """The name of a written function checking ``s``."""
        name = self._name("check")
        body: list[str] = []
        self._write(s, "v", body, 1)
        self.functions.append("\n".join([f"def {name}(v):", *body, "    return True"]))
        return name

    def _const(self, value: Any) -> str:
        name = self._name("C")
        self.consts[name] = value
        return name

    def _write(self, s: Any, v: str, out: list[str], depth: int) -> None:
        if not isinstance(s, dict):
            raise _Unsupported(repr(s))
        pad = "    " * depth
        number = _TYPE_EXPR["number"].format(v=v)
        for key, arg in s.items():
            if key in _ANNOTATIONS:
                continue
            if key == "$ref":
                if not (isinstance(arg, str) and arg.startswith("#/$defs/")):
                    raise _Unsupported(arg)
                self._write(self.root["$defs"][arg.removeprefix("#/$defs/")], v, out, depth)
            elif key == "type":
                names = [arg] if isinstance(arg, str) else arg
                if not (isinstance(names, list) and names and all(n in _TYPE_EXPR for n in names)):
                    raise _Unsupported(f"type {arg!r}")
                out.append(f"{pad}if not ({' or '.join(_TYPE_EXPR[n].format(v=v) for n in names)}):")
                out.append(f"{pad}    return False")
            elif key in ("minimum", "maximum"):
                if type(arg) not in (int, float):
                    raise _Unsupported(key)
                op = "<" if key == "minimum" else ">"
                out.append(f"{pad}if {number} and {v} {op} {arg!r}:")
                out.append(f"{pad}    return False")
            elif key in ("minLength", "minItems", "maxItems"):
                kind = "str" if key == "minLength" else "list"
                op = ">" if key == "maxItems" else "<"
                out.append(f"{pad}if isinstance({v}, {kind}) and len({v}) {op} {int(arg)}:")
                out.append(f"{pad}    return False")
            elif key in ("const", "enum"):
                values = [arg] if key == "const" else arg
                if not all(isinstance(c, str) for c in values):
                    raise _Unsupported(f"{key} of other than strings")  # jsonschema's own equality
                out.append(f"{pad}if not (isinstance({v}, str) and {v} in {self._const(frozenset(values))}):")
                out.append(f"{pad}    return False")
            elif key == "required":
                names = self._const(frozenset(arg))
                out.append(f"{pad}if isinstance({v}, dict) and not {names} <= {v}.keys():")
                out.append(f"{pad}    return False")
            elif key == "properties":
                out.append(f"{pad}if isinstance({v}, dict):")
                out.append(f"{pad}    missing = {self._const(object())}")
                for k, sub in arg.items():
                    x = self._name("x")
                    out.append(f"{pad}    {x} = {v}.get({k!r}, missing)")
                    out.append(f"{pad}    if {x} is not missing:")
                    inner: list[str] = []
                    self._write(sub, x, inner, depth + 2)
                    out.extend(inner or [f"{pad}        pass"])
            elif key == "additionalProperties":
                if "patternProperties" in s:
                    raise _Unsupported("additionalProperties beside patternProperties")
                known = self._const(frozenset(s.get("properties", {})))
                if arg is False:
                    out.append(f"{pad}if isinstance({v}, dict) and not {v}.keys() <= {known}:")
                    out.append(f"{pad}    return False")
                elif arg is not True:
                    extra = self.function(arg)
                    out.append(f"{pad}if isinstance({v}, dict):")
                    out.append(f"{pad}    for k, x in {v}.items():")
                    out.append(f"{pad}        if k not in {known} and not {extra}(x):")
                    out.append(f"{pad}            return False")
            elif key == "items":
                e = self._name("e")
                inner = []
                self._write(arg, e, inner, depth + 2)
                if inner:
                    out.append(f"{pad}if isinstance({v}, list):")
                    out.append(f"{pad}    for {e} in {v}:")
                    out.extend(inner)
            elif key == "oneOf":
                options = [self.function(sub) for sub in arg]
                out.append(f"{pad}if ({' + '.join(f'{o}({v})' for o in options)}) != 1:")
                out.append(f"{pad}    return False")
            else:
                raise _Unsupported(key)


@cache
def _fast_check(name: str) -> Callable[[Any], bool] | None:
    """The compiled check of schema ``name`` (:class:`_CheckWriter`), or None where the
    schema has a keyword it does not compile."""
    s = schema(name)
    writer = _CheckWriter(s)
    try:
        top = writer.function(s)
    except _Unsupported:
        return None
    namespace: dict[str, Any] = dict(writer.consts)
    exec("\n\n".join(writer.functions), namespace)  # noqa: S102 (source written above, from our schema)
    return namespace[top]


@cache
def _validator(name: str) -> jsonschema.protocols.Validator:
    s = schema(name)
    cls = jsonschema.validators.validator_for(s)
    cls.check_schema(s)
    return cls(s)


def validate(msg: Any, expected: str | None = None) -> dict[str, Any]:
    """Check ``msg`` against the schema it names (and that it is ``expected``)."""
    if not isinstance(msg, dict):
        raise MessageError(f"message must be a JSON object, got {type(msg).__name__}")
    name = msg.get("schema")
    if expected is not None and name != expected:
        raise MessageError(f"schema: expected {expected!r}, got {name!r}")
    if not isinstance(name, str) or name not in SCHEMAS:  # a list there is no key at all
        raise MessageError(f"schema: unknown message schema {name!r}")
    fast = _fast_check(name)
    if fast is not None and fast(msg):
        return msg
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
    except RecursionError:  # arrays in arrays, thousands deep: no message of ours
        raise MessageError("not valid JSON here: nested too deeply") from None
    return validate(msg, expected)

"""The JSON Schemas shipped with the package, and the one check of a document against them.

``piezo_ident/data/model.schema.json`` (MODEL.json, docs/file-formats.md) and
``controller.schema.json`` (CONTROLLER.json, section 3), both draft 2020-12.
:func:`check_document` refuses a document that does not match with one
sentence naming the file and the place in the document, as a path of keys and
indices (``axes/y/hysteresis/radii/1``).
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources

from piezo_ident.errors import ModelError

__all__ = ["MODEL_SCHEMA_FILE", "CONTROLLER_SCHEMA_FILE", "load_schema", "check_document"]

MODEL_SCHEMA_FILE = "model.schema.json"
CONTROLLER_SCHEMA_FILE = "controller.schema.json"
PLAN_SCHEMA_FILE = "plan.schema.json"

_TYPE_WORDS = {"number": "a number", "integer": "a whole number", "string": "a string", "array": "an array",
               "object": "a JSON object", "boolean": "true or false", "null": "null"}


@lru_cache(maxsize=None)
def _schema_text(name: str) -> str:
    return resources.files("piezo_ident.data").joinpath(name).read_text(encoding="utf-8")


def load_schema(name: str) -> dict:
    """A shipped schema (``"model.schema.json"``, ``"controller.schema.json"``) as a fresh dict."""
    return json.loads(_schema_text(name))


@lru_cache(maxsize=None)
def _validator(name: str):
    import jsonschema

    return jsonschema.Draft202012Validator(load_schema(name))


def check_document(doc, schema_name: str, source: str, what: str, error: type = ModelError) -> None:
    """Refuse ``doc`` unless it matches the shipped schema ``schema_name``.

    Parameters
    ----------
    doc : object
        The parsed JSON document.
    schema_name : str
        File name of the schema in ``piezo_ident/data``.
    source : str
        How messages name the document (usually its file name).
    what : str
        What the schema describes, for messages (``"model"``, ``"controller"``, ``"plan"``).
    error : type
        The exception raised (:class:`ModelError` by default; a plan the user edited is an InputError).

    Raises
    ------
    ModelError (or ``error``)
        ``"<source> does not match the <what> schema at <path>: <reason>."``, for the most
        relevant error (:func:`jsonschema.exceptions.best_match`).
    """
    import jsonschema

    err = jsonschema.exceptions.best_match(_validator(schema_name).iter_errors(doc))
    if err is None:
        return
    where = "/".join(str(p) for p in err.absolute_path) or "the top level"
    meaning = err.schema.get("description", "") if isinstance(err.schema, dict) else ""
    hint = f" ({meaning.rstrip('.')})" if meaning and len(meaning) <= 80 else ""
    raise error(f"{source} does not match the {what} schema at {where}: {_reason(err)}{hint}")


def _reason(err) -> str:
    """The error in plain words (jsonschema's own message where it is already plain)."""
    kind, expected, value = err.validator, err.validator_value, err.instance
    if kind == "type":
        types = expected if isinstance(expected, list) else [expected]
        return f"{_show(value)} is not {' or '.join(_TYPE_WORDS.get(t, t) for t in types)}"
    if kind == "minimum":
        return (f"it must be non-negative, not {_show(value)}" if expected == 0
                else f"it must be at least {expected}, not {_show(value)}")
    if kind == "exclusiveMinimum":
        return (f"it must be positive, not {_show(value)}" if expected == 0
                else f"it must be more than {expected}, not {_show(value)}")
    if kind == "const":
        return f"it must be {_show(expected)}, not {_show(value)}"
    if kind in ("minItems", "maxItems") and isinstance(value, list):
        bound = "at least" if kind == "minItems" else "at most"
        return f"it has {len(value)} {'entry' if len(value) == 1 else 'entries'} where {bound} {expected} are needed"
    return _short(err.message)


def _show(value) -> str:
    try:
        text = json.dumps(value, allow_nan=True)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _short(msg: str, limit: int = 160) -> str:
    msg = " ".join(msg.split())
    return msg if len(msg) <= limit else msg[: limit - 3] + "..."

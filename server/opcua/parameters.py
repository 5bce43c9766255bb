"""``StartSingleJob``'s vendor-specific ``Parameters``: per-job overrides of the recipe's processing.

OPC 40100 leaves the argument (an array of ``BaseDataType``) to the vendor. Relief reads each
element as a key and a value, either a ``KeyValuePair`` (``Key`` a QualifiedName, ``Value`` a
Variant) or a String ``"key=value"`` (the value read as JSON when it parses, else as text):

==============================  ===============================================================
``methods``                     normal solvers, a list or a comma-separated String (``"l2,robust"``)
``foil``                        Boolean: extract the foil and measure its misalignment
``outputs``                     artifact kinds, a list or a comma-separated String
``METHOD.NAME``                 a solver parameter, e.g. ``robust.shadow_threshold = 0.05``
==============================  ===============================================================

They map onto the fields of the ``POST /v1/inspections`` body, so they override the recipe exactly as
the REST fields do and are checked by the same contracts. An element that is neither form, a key
given twice or an unknown key raises :class:`ValueError` naming it (the caller answers
``BadInvalidArgument``): a parameter the station cannot honour is never dropped in silence.
"""

from __future__ import annotations

import json

__all__ = ["body_fields"]

_LISTS = ("methods", "outputs")


def _pair(item) -> tuple[str, object]:
    """``(key, value)`` of one element: a KeyValuePair or a ``"key=value"`` String."""
    from asyncua import ua

    item = item.Value if isinstance(item, ua.Variant) else item
    if isinstance(item, ua.KeyValuePair):
        key = item.Key.Name if isinstance(item.Key, ua.QualifiedName) else str(item.Key or "")
        value = item.Value.Value if isinstance(item.Value, ua.Variant) else item.Value
        return key, value
    if isinstance(item, str) and "=" in item:
        key, text = (s.strip() for s in item.split("=", 1))
        try:
            return key, json.loads(text)
        except ValueError:
            return key, text
    raise ValueError(f"element {item!r} is neither a KeyValuePair nor a 'key=value' String")


def body_fields(parameters) -> dict:
    """The ``InspectionCreate`` fields that ``parameters`` (``StartSingleJob``'s array, or None) set.

    Returns ``{}`` for a null or empty array; raises :class:`ValueError` naming a malformed element,
    a repeated key or a key that is not ``methods``, ``foil``, ``outputs`` or ``METHOD.NAME``.
    """
    value = getattr(parameters, "Value", parameters)
    items = [] if value is None else value if isinstance(value, (list, tuple)) else [value]
    fields: dict = {}
    seen: set[str] = set()
    for item in items:
        key, val = _pair(item)
        if key in seen:
            raise ValueError(f"parameter {key!r} is given twice")
        seen.add(key)
        if key in _LISTS:
            fields[key] = [s.strip() for s in val.split(",")] if isinstance(val, str) else val
        elif key == "foil":
            fields[key] = val
        elif key.count(".") == 1 and all(key.split(".")):
            method, name = key.split(".")
            fields.setdefault("params", {}).setdefault(method, {})[name] = val
        else:
            raise ValueError(f"unknown parameter {key!r} (methods, foil, outputs or METHOD.NAME)")
    return fields

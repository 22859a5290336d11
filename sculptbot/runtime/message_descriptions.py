"""What a message type looks like to readers outside the codec (sculptbot/runtime/messages.py): its JSON
schema as framed on the wire (the MCAP channel schemas of sculptbot/runtime/recordings.py) and the limits of
its fields (docs/LIMITS.md, written by `python -m scripts.limits_doc`)."""
from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any

import numpy as np

def _json_type(annotation, meta) -> dict:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return {"anyOf": [_json_type(a, meta) for a in typing.get_args(annotation)]}
    if annotation is type(None):
        return {"type": "null"}
    if annotation is np.ndarray:
        return {"type": "object", "description": "numpy array",
                "properties": {"__nd__": {"type": "string", "const": meta.get("dtype")} if meta.get("dtype")
                               else {"type": "string"},
                               "shape": {"type": "array", "items": {"type": "integer"}},
                               "data": {"type": "string", "contentEncoding": "binary"}},
                **({"description": f"numpy array, shape at most {meta['max_shape']}"} if meta.get("max_shape") else {})}
    simple = {float: "number", int: "integer", str: "string", bool: "boolean", bytes: "string"}
    if annotation in simple:
        out = {"type": simple[annotation]}
        if meta.get("range"):
            out["minimum"], out["maximum"] = meta["range"]
        if meta.get("max_len"):
            out["maxLength"] = meta["max_len"]
        return out
    if origin in (list, tuple):
        args = [a for a in typing.get_args(annotation) if a is not Ellipsis]
        return {"type": "array", "items": _json_type(args[0], {}) if args else {}}
    if origin is dict or annotation is dict or annotation is Any:
        return {"type": "object", **({"description": f"at most {meta['max_bytes']} bytes of msgpack"}
                                     if meta.get("max_bytes") else {})}
    if dataclasses.is_dataclass(annotation):
        return _object_schema(annotation)
    return {}


def _object_schema(cls) -> dict:
    hints = typing.get_type_hints(cls)
    return {"type": "object",
            "properties": {f.name: _json_type(hints[f.name], f.metadata)
                           for f in dataclasses.fields(cls) if f.name != "header"}}


def json_schema(cls) -> dict:
    """JSON schema of a message as it is framed on the wire (used for MCAP channel schemas)."""
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": f"{cls.SCHEMA} v{cls.VERSION}",
            "type": "object",
            "properties": {"schema": {"const": cls.SCHEMA}, "version": {"const": cls.VERSION},
                           "header": {"type": "array", "description": "[source, seq, stamp_ns] or [source, seq, stamp_ns, cause]"},
                           "body": _object_schema(cls)}}


def limits(cls) -> list[tuple[str, str]]:
    """(field, limit) for every field of a message (nested dataclasses included), as docs/LIMITS.md lists
    them; "" where a field has none."""
    rows = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name == "header":
            continue
        m, annotation = f.metadata, hints[f.name]
        kinds = [a for a in typing.get_args(annotation) if a is not type(None)] or [annotation]
        if m.get("range"):
            limit = f"{m['range'][0]} .. {m['range'][1]}"
        elif m.get("max_len"):
            limit = f"at most {m['max_len']} characters"
        elif m.get("max_bytes"):
            limit = f"at most {m['max_bytes']} bytes encoded"
        elif m.get("max_shape"):
            limit = "shape at most " + "x".join("any" if d is None else str(d) for d in m["max_shape"])
        elif m.get("shape") and all(w is not None for w in m["shape"]):
            limit = f"shape {tuple(m['shape'])}"
        elif kinds[0] is bool:
            limit = "true / false"
        elif dataclasses.is_dataclass(kinds[0]):
            rows += [(f"{f.name}.{n}", lim) for n, lim in limits(kinds[0])]
            continue
        else:
            limit = ""
        rows.append((f.name, limit))
    return rows

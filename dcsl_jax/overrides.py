"""`--set key=value` as Python values, and their types checked against a dataclass: the
parsing every command line and experiment script shares (config.py checks the extraction
Config's groups with it, agents/config.py the downstream config). A leaf: imports nothing
from the package."""
from __future__ import annotations

import argparse
import ast
import dataclasses


_TYPES = {"int": (int,), "float": (int, float), "bool": (bool,), "str": (str,),
          "None": (type(None),), "tuple": (tuple,), "dict": (dict,), "list": (list,)}


def _accepted(annotation: str):
    """The Python types a field annotation (a string: `from __future__ import
    annotations`) accepts, or None where it says Any or something this check does not
    read."""
    out = []
    for part in annotation.replace("Optional[", "None | ").rstrip("]").split("|"):
        name = part.strip().split("[")[0]
        if name not in _TYPES:
            return None
        out += _TYPES[name]
    return tuple(out)


def check_types(cls, values: dict, prefix: str = "") -> None:
    """Raise ValueError naming the first of `values` (field -> value) that is not of the
    type the dataclass `cls` declares for it (an int is a float too; a bool is not an
    int): a user's `--set key=value` is checked before anything runs or is written."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key, value in values.items():
        accepted = _accepted(str(fields[key].type)) if key in fields else None
        if accepted is None:
            continue
        if isinstance(value, bool) and bool not in accepted or not isinstance(value, accepted):
            raise ValueError(f"{prefix}{key}={value!r}: expected {fields[key].type}, got "
                             f"{type(value).__name__}")


def parse_override(text: str):
    """`"key=value"` -> (key, value): the value a Python literal where it parses as one
    (a list becomes a tuple), else the string; what `--set` takes (an argparse type: a
    malformed item raises argparse.ArgumentTypeError)."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--set expects key=value, got {text!r}")
    key, raw = text.split("=", 1)
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw
    if isinstance(value, list):
        value = tuple(value)
    return key.strip(), value


def parse_variants(text: str) -> dict[str, dict]:
    """`"base:;ema:model.target_encoder=ema,data.obs_norm=True"` -> {"base": {}, "ema":
    {...}}: named sets of Config overrides (values parsed as by --set), for the experiment scripts. The
    names become run directories, so they are letters, digits, '.', '_' and '-'."""
    variants = {}
    for item in filter(None, (part.strip() for part in text.split(";"))):
        name, sep, body = item.partition(":")
        if not sep or not name.strip():
            raise ValueError(f"variant {item!r}: expected name:key=value,key=value")
        if not all(c.isalnum() or c in "._-" for c in name.strip()):
            raise ValueError(f"variant name {name.strip()!r}: use letters, digits, '.', '_', '-'")
        if name.strip() in variants:
            raise ValueError(f"variant {name.strip()!r} named twice")
        try:
            variants[name.strip()] = dict(parse_override(kv) for kv in filter(None, body.split(",")))
        except argparse.ArgumentTypeError as err:
            raise ValueError(f"variant {name.strip()!r}: {err}") from None
    return variants

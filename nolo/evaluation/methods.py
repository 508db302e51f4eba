"""Method specs: {name: spec or [spec per training seed]}, parsed from the command line
(`parse_methods`), checked and normalised before a run (specs travel to worker processes and
into every result line, so they must be JSON)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def _value(text: str):
    """A CLI value: JSON when it parses (numbers, true/false, null), else the string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_methods(items: list[str]) -> dict[str, list[dict]]:
    """Method specs from command-line items "NAME=KIND[:key=value,key=value...]".

    A name given again adds a training seed: "nolo=nolo:run_dir=runs/s0" "nolo=nolo:run_dir=runs/s1".
    An item ending in .json is a file holding {name: spec or [specs]}.
    """
    out: dict[str, list[dict]] = {}
    for item in items:
        if item.endswith(".json") and "=" not in item:
            path = Path(item)
            if not path.is_file():
                raise ValueError(f"methods file not found: {path}")
            try:
                data = json.loads(path.read_text())
            except json.JSONDecodeError as exc:
                raise ValueError(f"methods file {path} is not JSON: {exc}") from None
            if not isinstance(data, dict):
                raise ValueError(f"methods file {path} must hold an object {{name: spec or [specs]}}")
            for name, specs in data.items():
                out.setdefault(name, []).extend([specs] if isinstance(specs, dict) else list(specs))
            continue
        name, eq, rest = item.partition("=")
        if not eq or not name or not rest:
            raise ValueError(f"bad method {item!r}: expected NAME=KIND[:key=value,...], e.g. nolo=nolo:run_dir=runs/nolo")
        kind, _, args = rest.partition(":")
        spec: dict = {"kind": kind}
        for pair in filter(None, args.split(",")):
            key, eq, value = pair.partition("=")
            if not eq or not key:
                raise ValueError(f"bad method argument {pair!r} in {item!r}: expected key=value")
            spec[key] = _value(value)
        out.setdefault(name, []).append(spec)
    if not out:
        raise ValueError("no method given")
    return out


def normalise_methods(methods: dict[str, Any]) -> dict[str, list[dict]]:
    """{name: spec or [spec per training seed]} -> {name: [spec, ...]}, validated."""
    if not isinstance(methods, dict) or not methods:
        raise ValueError("methods must be a non-empty dict {name: spec or list of specs}")
    out = {}
    for name, specs in methods.items():
        if not isinstance(name, str) or not name or any(c in name for c in "/\\\n"):
            raise ValueError(f"bad method name {name!r}")
        specs = [specs] if isinstance(specs, dict) else list(specs)
        if not specs:
            raise ValueError(f"method {name!r} has no spec")
        for s in specs:
            make_policy_check(name, {k: (os.fspath(v) if isinstance(v, os.PathLike) else v) for k, v in s.items()} if isinstance(s, dict) else s)
        # paths become strings: specs are stored in every result line and sent to workers
        out[name] = [{k: (os.fspath(v) if isinstance(v, os.PathLike) else v) for k, v in s.items()} for s in specs]
    return out


def make_policy_check(name: str, spec: dict) -> None:
    from nolo.evaluation.policies import POLICY_KINDS

    if not isinstance(spec, dict) or spec.get("kind") not in POLICY_KINDS:
        raise ValueError(f"method {name!r}: spec needs 'kind' in {', '.join(POLICY_KINDS)}, got {spec!r}")
    if spec["kind"] == "nolo" and not (Path(str(spec.get("run_dir", ""))) / "config.json").is_file():
        raise ValueError(f"method {name!r}: run_dir {spec.get('run_dir')!r} is not a training run folder")
    try:
        json.dumps(spec)
    except TypeError:
        raise ValueError(f"method {name!r}: spec must be JSON-serialisable (worker processes rebuild it)") from None

"""JSON Schemas generated from the code: one file per wire message (toatrack.messages'
Structs, the replay's pair kinds) and one of the scenario file (toatrack.scenario's
Structs, the [estimator] table from the
estimator registry's built-ins), so the docs cannot drift from what the decoders accept.

    python -m toatrack.schemas docs/schemas           # (re)write them
    python -m toatrack.schemas --check docs/schemas   # exit 1 if any is missing or stale

A message travels as a msgpack map; its schema describes that map once decoded (JSON
cannot hold what msgpack refuses anyway: NaN, infinities).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import msgspec

from . import messages, pair_messages

DRAFT = "https://json-schema.org/draft/2020-12/schema"
DEFAULT_DIR = Path("docs/schemas")


def _message_schema(kind: str, cls: type) -> dict:
    _, components = msgspec.json.schema_components([cls])
    body = dict(components[cls.__name__])  # messages are flat: their only component
    props = {name: dict(p) for name, p in body.pop("properties").items()}
    props["v"]["description"] = "the schema version (an unknown one is dropped)"
    # defaulted for the Python builders, but a decoder refuses a message without it
    # (messages._Message._check): required on the wire
    props["sent"].pop("default", None)
    props["sent"]["not"] = {"const": 0}
    wire_required = set(body.pop("required")) | {"sent"}
    required = [name for name in props if name in wire_required]
    return {"$schema": DRAFT, "$id": f"{kind}.schema.json",
            "title": f"toatrack {cls.__name__} message, schema v{messages.SCHEMA_VERSION}",
            "description": (f"{body.pop('description')} Published as a msgpack map on "
                            f"toatrack/<run>/{kind}/..., Zenoh encoding "
                            f"{messages.ENCODINGS[kind]!r}. Fields not listed are ignored."),
            **{k: v for k, v in body.items() if k != "title"},
            "properties": props, "required": required}


def schemas() -> dict[str, dict]:
    """{file name: JSON Schema} of every generated schema."""
    from .scenario import scenario_schema

    out = {f"{kind}.schema.json": _message_schema(kind, cls)
           for kind, cls in messages.MESSAGE_TYPES.items()}
    for cls in (pair_messages.TdoaPair, pair_messages.PairEstimate):  # a replayed flight
        out[f"{cls.kind}.schema.json"] = pair_messages.schema(cls)
    out["scenario.schema.json"] = {**scenario_schema(), "$id": "scenario.schema.json"}
    return out


def render(schema: dict) -> str:
    return json.dumps(schema, indent=2, ensure_ascii=False) + "\n"


def stale(directory: Path) -> list[str]:
    """File names in `directory` that are missing or differ from the generated ones."""
    return [name for name, schema in schemas().items()
            if not (directory / name).is_file()
            or (directory / name).read_text(encoding="utf-8") != render(schema)]


def write(directory: Path) -> list[str]:
    """Write every schema into `directory`; the names of the files that changed."""
    directory.mkdir(parents=True, exist_ok=True)
    changed = stale(directory)
    for name, schema in schemas().items():
        if name in changed:
            (directory / name).write_text(render(schema), encoding="utf-8")
    return changed


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m toatrack.schemas", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--check", action="store_true",
                   help="write nothing; exit 1 if a schema file is missing or out of date")
    p.add_argument("directory", type=Path, nargs="?", default=DEFAULT_DIR,
                   help=f"where the schema files are (default {DEFAULT_DIR})")
    args = p.parse_args(argv)
    if args.check:
        bad = stale(args.directory)
        for name in bad:
            print(f"out of date: {args.directory / name} (run python -m toatrack.schemas "
                  f"{args.directory})", file=sys.stderr)
        return 1 if bad else 0
    for name in write(args.directory):
        print(f"wrote {args.directory / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

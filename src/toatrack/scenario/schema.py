"""The JSON Schema of a scenario file (docs/schemas/scenario.json, written by
`python -m toatrack.schemas`): the file's Structs, with the [estimator] table's from the
registry spliced in. Apart from the loader because only the schema writer needs it.
"""

from __future__ import annotations

from typing import Any

import msgspec
import numpy as np

from .. import estimator_registry
from .sections import ScenarioFile


def scenario_schema() -> dict:
    """JSON Schema of a scenario file (the [estimator] table from the registry)."""
    def hook(tp: type) -> dict[str, Any]:
        if tp is np.ndarray:
            return {"type": "array", "items": {"type": "number"}}
        raise NotImplementedError(tp)  # msgspec: an unsupported type

    (schema,), components = msgspec.json.schema_components(
        [ScenarioFile], schema_hook=hook, ref_template="#/$defs/{name}")
    (est,), est_components = msgspec.json.schema_components(
        [estimator_registry.estimator_section_type()], schema_hook=hook,
        ref_template="#/$defs/{name}")
    components.update(est_components)
    components["ScenarioFile"]["properties"]["estimator"] = {
        **est, "description": components["ScenarioFile"]["properties"]["estimator"].get(
            "description", "")}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": "toatrack scenario file", **schema, "$defs": components}

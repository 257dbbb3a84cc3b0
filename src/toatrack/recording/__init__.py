"""Rerun recordings of one run (design.md §5): the entity layout and the default blueprint
(layout.py, blueprint.py), the writer with its live viewer (writer.py), the file tools
(files.py: segments, read, verify, optimize, repair). docs/recording.md has the layout.

    with RunRecording("example1-wmma-seed0", "run.rrd", dimension=2, capture_radius=0.5,
                      view=True) as rec:       # also stream to the pinned viewer
        install_close_on_signal(rec)            # SIGTERM / Ctrl-C still leave a valid file
        rec.log_anchors({"anchor/0": [0, 0], ...})
        rec.log_truth(j, "target/0", p, v)
        rec.log_toa(j, "anchor/3", "target/0", toa)
        rec.log_estimate(j, estimate, latency_s=0.004)
        rec.log_command(j, cmd)

The names below are loaded on first use (PEP 562): importing this package, or its light
modules (layout, files, viewer), costs no Rerun import; the recorder service goes ready
before it pays for one.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# name -> the submodule that defines it
_WHERE = {
    "RunRecording": "writer", "install_close_on_signal": "writer", "spawn_viewer": "writer",
    "default_blueprint": "blueprint",
    "RecordingDamaged": "files", "next_segment": "files", "optimize": "files",
    "read_blobs": "files", "read_entities": "files", "read_events": "files",
    "read_static_entities": "files", "repair": "files", "rerun_executable": "files",
    "segment_path": "files", "segments": "files", "verify": "files",
    "DEFAULT_VIEWER_PORT": "viewer", "viewer_url": "viewer", "viewer_url_arg": "viewer",
    "TARGET_COLOR_ESTIMATE": "layout", "TARGET_COLOR_TRUTH": "layout",
    "mobile_colors": "layout", "world_path": "layout",
}

__all__ = [
    "DEFAULT_VIEWER_PORT",
    "RecordingDamaged",
    "RunRecording",
    "TARGET_COLOR_ESTIMATE",
    "TARGET_COLOR_TRUTH",
    "default_blueprint",
    "install_close_on_signal",
    "mobile_colors",
    "next_segment",
    "optimize",
    "read_blobs",
    "read_entities",
    "read_events",
    "read_static_entities",
    "repair",
    "rerun_executable",
    "segment_path",
    "segments",
    "spawn_viewer",
    "verify",
    "viewer_url",
    "viewer_url_arg",
    "world_path",
]


def __getattr__(name: str) -> Any:
    where = _WHERE.get(name)
    if where is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{where}", __name__), name)
    globals()[name] = value  # the next lookup is a plain one
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_WHERE])


if TYPE_CHECKING:  # what mypy and editors see
    from .blueprint import default_blueprint
    from .files import (
        RecordingDamaged,
        next_segment,
        optimize,
        read_blobs,
        read_entities,
        read_events,
        read_static_entities,
        repair,
        rerun_executable,
        segment_path,
        segments,
        verify,
    )
    from .layout import TARGET_COLOR_ESTIMATE, TARGET_COLOR_TRUTH, mobile_colors, world_path
    from .viewer import DEFAULT_VIEWER_PORT, viewer_url, viewer_url_arg
    from .writer import RunRecording, install_close_on_signal, spawn_viewer

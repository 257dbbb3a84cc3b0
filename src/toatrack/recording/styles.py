"""The static styling of a recording's entities (colours, radii, labels, series names),
logged once per entity: a temporal row then carries only its value."""

from __future__ import annotations

from typing import Any

import rerun as rr

from . import layout as L
from .columns import Archetypes


class Styler:
    """Logs each entity's style the first time it is used (`styled`: the paths done)."""

    def __init__(self, stream: rr.RecordingStream, arch: Archetypes, dimension: int) -> None:
        self._rec = stream
        self._arch = arch
        self.dimension = dimension
        self.styled: set[str] = set()

    def once(self, path: str, *archetypes: Any) -> None:
        # callers on hot paths test `path not in self.styled` first: building the archetype
        # costs more than logging it
        if path not in self.styled:
            self.styled.add(path)
            self._rec.log(path, *archetypes, static=True)

    def series(self, path: str, color: tuple[int, ...], name: str) -> None:
        if path not in self.styled:
            self.once(path, rr.SeriesLines(colors=[color], names=[name]))

    def emitter(self, emitter: str) -> None:
        base = L.world_path(emitter)
        if base + "/truth" in self.styled:
            return
        c_truth, c_est = L.emitter_colors(emitter)
        label = L.emitter_label(emitter)
        P, S = self._arch.Points, self._arch.Strips
        self.once(base + "/truth", P.from_fields(
            colors=[c_truth], radii=[L.POINT_TRUTH], labels=[f"{label} (truth)"],
            show_labels=False))
        self.once(base + "/estimate", P.from_fields(
            colors=[c_est], radii=[L.POINT_ESTIMATE], labels=[f"{label} (estimate)"],
            show_labels=False))
        self.once(base + "/truth_trail",
                         S.from_fields(colors=[c_truth], radii=[L.LINE_TRUTH]))
        self.once(base + "/estimate_trail",
                         S.from_fields(colors=[c_est], radii=[L.LINE_ESTIMATE]))
        self.once(L.error_path(emitter),
                         rr.SeriesLines(colors=[c_est], names=[f"{label} error"]))
        kind, _, index = emitter.partition("/")
        if kind == "mobile":
            self.once(L.range_path(int(index)), rr.SeriesLines(
                colors=[c_est], names=[f"mobile {index} range (estimated)"]))
            self.once(L.true_range_path(int(index)), rr.SeriesLines(
                colors=[c_truth], names=[f"mobile {index} range (true)"]))
            self.once(base + "/command", self._arch.Arrows.from_fields(
                colors=[c_truth], radii=[L.LINE_ESTIMATE]))

    def extras(self, emitter: str) -> None:
        """Styling of the covariance, SDP fix and NEES entities (trackers that have them)."""
        base = L.world_path(emitter)
        if base + "/sdp" in self.styled:
            return
        c_truth, c_est = L.emitter_colors(emitter)
        label = L.emitter_label(emitter)
        self.once(base + "/sdp", self._arch.Points.from_fields(
            colors=[L.SDP_COLOR], radii=[L.POINT_SDP], labels=[f"{label} (SDP fix)"],
            show_labels=False))
        if self.dimension == 3:
            self.once(base + "/covariance", rr.Ellipsoids3D.from_fields(
                colors=[c_est + (120,)], line_radii=[L.LINE_COVARIANCE],
                fill_mode="MajorWireframe"))
        else:
            self.once(base + "/covariance", self._arch.Strips.from_fields(
                colors=[c_est + (160,)], radii=[L.LINE_COVARIANCE]))
        light = tuple(int(round(c + 0.6 * (255 - c))) for c in c_est)
        self.once(L.bound_path(emitter), rr.SeriesLines(
            colors=[light], names=[f"{label} 2-sigma (tracker)"]))
        self.once(L.sdp_error_path(emitter), rr.SeriesLines(
            colors=[L.SDP_COLOR], names=[f"{label} error (SDP fix)"]))
        self.once(L.nees_path(emitter), rr.SeriesLines(
            colors=[c_est], names=[f"{label} NEES"]))

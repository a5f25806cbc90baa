"""A transform tree like tf2's, in NumPy: static and time-stamped transforms, chains, interpolated lookups.

Why not tf2: tf2_ros and tf2_msgs have no pip wheels, and offline replay needs no listener, only the
arithmetic. Each frame has one parent; an edge is either static (valid at every time) or a track of
stamped transforms. ``lookup(target, source, t)`` walks both frames up to their common ancestor and
composes the edges at time ``t``, each dynamic edge interpolated between its two bracketing transforms
(linear translation, slerp rotation, exactly as camera poses are, riav_ros.sync.interpolate_pose) when
they are at most ``max_gap`` apart: the gap rule of the pose topic. The result is the pose of ``source``
in ``target`` (``target_from_source``, so ``lookup('map', 'camera_optical', t)`` is camera-to-world).

Failures raise TransformLookupError with a reason: ``no_path`` (frames not connected; the message lists
the frames seen), ``pose_too_old`` (before a link's first transform), ``pose_timeout`` (after its last),
``pose_gap`` (bracketing transforms too far apart).
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

from riav_ros.sync import interpolate_pose

__all__ = ["TransformTree", "TransformLookupError"]

_SAME_STAMP_S = 1e-6  # stamps closer than this are the same instant (float seconds of epoch-sized stamps)
_FRAMES_SHOWN = 40


class TransformLookupError(LookupError):
    """A lookup the tree cannot answer; ``reason`` is a short code for drop counters."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass
class _Edge:
    parent: str
    static: np.ndarray | None = None          # parent_from_child, valid at all times
    stamps: list[float] = field(default_factory=list)
    transforms: list[np.ndarray] = field(default_factory=list)

    def at(self, child: str, stamp: float, max_gap: float) -> np.ndarray:
        if self.static is not None:
            return self.static
        stamps = self.stamps
        i = bisect.bisect_left(stamps, stamp - _SAME_STAMP_S)
        if i < len(stamps) and abs(stamps[i] - stamp) <= _SAME_STAMP_S:
            return self.transforms[i]
        link = f"{self.parent} -> {child}"
        if i == 0:
            raise TransformLookupError("pose_too_old", f"{stamp:.3f} s is before the first transform {link} "
                                       f"({stamps[0]:.3f} s)")
        if i == len(stamps):
            raise TransformLookupError("pose_timeout", f"{stamp:.3f} s is after the last transform {link} "
                                       f"({stamps[-1]:.3f} s)")
        t0, t1 = stamps[i - 1], stamps[i]
        if t1 - t0 > max_gap + _SAME_STAMP_S:
            raise TransformLookupError("pose_gap", f"the transforms {link} bracketing {stamp:.3f} s are "
                                       f"{t1 - t0:.3f} s apart (max_pose_gap {max_gap} s)")
        return interpolate_pose(self.transforms[i - 1], self.transforms[i], (stamp - t0) / (t1 - t0))


class TransformTree:
    """Frames and their transforms; add in any order, look up at any time (see the module docstring)."""

    def __init__(self) -> None:
        self._edges: dict[str, _Edge] = {}

    @property
    def frames(self) -> list[str]:
        """Every frame named by a transform, sorted."""
        return sorted(set(self._edges) | {e.parent for e in self._edges.values()})

    def add(self, parent: str, child: str, parent_from_child: np.ndarray, stamp: float = 0.0, *,
            static: bool = False) -> None:
        """One transform (the pose of ``child`` in ``parent``). A new parent for a child replaces the old edge;
        a dynamic transform at an existing stamp replaces that one."""
        if not parent or not child or parent == child:
            raise ValueError(f"a transform needs two different frame names, got {parent!r} -> {child!r}")
        T = np.asarray(parent_from_child, dtype=np.float64)
        edge = self._edges.get(child)
        if edge is None or edge.parent != parent or (edge.static is not None) != static:
            edge = self._edges[child] = _Edge(parent)
        if static:
            edge.static = T
            return
        i = bisect.bisect_left(edge.stamps, stamp - _SAME_STAMP_S)
        if i < len(edge.stamps) and abs(edge.stamps[i] - stamp) <= _SAME_STAMP_S:
            edge.transforms[i] = T
        else:
            edge.stamps.insert(i, stamp)
            edge.transforms.insert(i, T)

    def _chain(self, frame: str) -> list[str]:
        """``frame``, its parent, ... up to its root."""
        chain = [frame]
        while (edge := self._edges.get(chain[-1])) is not None and edge.parent not in chain:
            chain.append(edge.parent)
        return chain

    def path_exists(self, target: str, source: str) -> bool:
        return bool(set(self._chain(target)) & set(self._chain(source)))

    def _describe(self) -> str:
        frames = self.frames
        shown = ", ".join(frames[:_FRAMES_SHOWN]) + (f", ... ({len(frames)} in all)" if len(frames) > _FRAMES_SHOWN
                                                     else "")
        return f"frames seen: {shown or '(none)'}"

    def _from_ancestor(self, chain: list[str], depth: int, stamp: float, max_gap: float) -> np.ndarray:
        """chain[depth]_from_chain[0]: the edges from chain[0] up to its ancestor chain[depth], composed."""
        T = np.eye(4)
        for child in reversed(chain[:depth]):
            T = T @ self._edges[child].at(child, stamp, max_gap)
        return T

    def lookup(self, target: str, source: str, stamp: float, max_gap: float = 0.1) -> np.ndarray:
        """4x4 ``target_from_source`` at ``stamp`` (seconds); TransformLookupError when it cannot be had."""
        up_source, up_target = self._chain(source), self._chain(target)
        common = next((f for f in up_source if f in up_target), None)
        if common is None:
            raise TransformLookupError("no_path", f"no transform chain connects {target!r} and {source!r} "
                                       f"({self._describe()})")
        common_from_source = self._from_ancestor(up_source, up_source.index(common), stamp, max_gap)
        common_from_target = self._from_ancestor(up_target, up_target.index(common), stamp, max_gap)
        return np.linalg.inv(common_from_target) @ common_from_source

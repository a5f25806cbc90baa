"""A transform tree like tf2's, in NumPy: static and time-stamped transforms, chains, interpolated lookups.

Why not tf2: tf2_ros and tf2_msgs have no pip wheels, and offline replay needs no listener, only the
arithmetic. ``lookup(target, source, t)`` walks both frames up to their common ancestor and composes the
links at time ``t``, each dynamic link interpolated between its two bracketing transforms (linear
translation, slerp rotation, exactly as camera poses are, riav_ros.inputs.sync.interpolate_pose) when they are at
most ``max_gap`` apart: the gap rule of the pose topic. The result is the pose of ``source`` in ``target``
(``target_from_source``, so ``lookup('map', 'camera_optical', t)`` is camera-to-world).

Rules, as tf2::BufferCore keeps them:

* Each child frame has one parent at a time. Every stamped transform records its parent, so a new parent
  applies from its stamp on and the transforms under the old parent stay for earlier times; a lookup never
  interpolates across a change of parent.
* A static transform is kept without time limit; the stamped ones of a child are kept while they are at
  most ``buffer_duration`` (tf2's cache_time, 10 s by default) older than that child's newest stamp, and an
  older one arriving later is refused. A child that has both keeps both: its stamped transforms answer
  lookups, the static one is never lost by them nor they by it.
* A transform that would close a loop (``cam -> map`` added to ``map -> odom -> cam``) or put a frame more
  than MAX_DEPTH (1000, tf2's MAX_GRAPH_DEPTH) links below its root is refused: TransformRefusedError, counted
  by reason in ``refused``. Lookups also stop at MAX_DEPTH links.

Cost: a transform with a newer stamp than its child's newest is appended; an out-of-order one waits in a
side list that is merged into the sorted history (one sort of a sorted run plus the arrivals) before the next
lookup or once the history has doubled, when the window is also applied, so inserts are amortised
O(log n) and the history holds at most twice the window plus 64 transforms. A lookup costs
O(depth * log n).

Lookups raise TransformLookupError with a reason: ``no_path`` (frames not connected, or only through a loop
or more than MAX_DEPTH links; the message lists the frames seen), ``pose_too_old`` (before a link's first
transform), ``pose_timeout`` (after its last), ``pose_gap`` (bracketing transforms too far apart, or under
different parents). Frame names in messages are clipped (riav_core.text.clip_repr).
"""
from __future__ import annotations

import bisect
import math
from collections import Counter
from operator import itemgetter

import numpy as np

from riav_core.text import clip_repr
from riav_ros.inputs.sync import interpolate_pose
from riav_ros.messages.drop_error import DropError

__all__ = ["TransformTree", "TransformLookupError", "TransformRefusedError", "MAX_DEPTH", "DEFAULT_BUFFER_DURATION"]

MAX_DEPTH = 1000  # links from a frame up to its root (tf2's MAX_GRAPH_DEPTH)
DEFAULT_BUFFER_DURATION = 10.0  # seconds of stamped history per child (tf2's default cache_time)
_SAME_STAMP_S = 1e-6  # stamps closer than this are the same instant (float seconds of epoch-sized stamps)
_FRAMES_SHOWN = 40
_NAME_SHOWN = 60
_SLACK = 64  # stamped transforms a child may gather beyond twice its last settled size before a settle


def _shown(frame: str) -> str:
    """A frame name for a message: as it is when short and printable, else clipped."""
    return frame if len(frame) <= _NAME_SHOWN and frame.isprintable() else clip_repr(frame, _NAME_SHOWN)


def _link_text(parent: str, child: str) -> str:
    return f"{_shown(parent)} -> {_shown(child)}"


class TransformLookupError(DropError, LookupError):
    """A lookup the tree cannot answer; ``reason`` is a short code for drop counters."""


class TransformRefusedError(DropError, ValueError):
    """A transform the tree does not take (``reason``: cycle, too_deep, old_data); counted in ``refused``."""


_Entry = tuple[float, int, str, np.ndarray]  # (stamp, arrival number, parent, parent_from_child)


class _Track:
    """The stamped transforms of one child frame, each with its parent, sorted by stamp once settled."""

    __slots__ = ("entries", "stamps", "pending", "arrivals", "settled_size")

    def __init__(self) -> None:
        self.entries: list[_Entry] = []  # sorted, one per instant; the last is the newest of all
        self.stamps: list[float] = []    # entries' stamps, for bisect
        self.pending: list[_Entry] = []  # out-of-order arrivals, merged by settle()
        self.arrivals = 0
        self.settled_size = 0

    def __len__(self) -> int:
        return len(self.entries) + len(self.pending)

    @property
    def newest(self) -> float:
        return self.stamps[-1]

    def add(self, stamp: float, parent: str, T: np.ndarray) -> bool:
        """Store one transform; True when it waits in ``pending`` for a settle."""
        self.arrivals += 1
        entry = (stamp, self.arrivals, parent, T)
        if not self.entries or stamp > self.stamps[-1] + _SAME_STAMP_S:
            self.entries.append(entry)
            self.stamps.append(stamp)
            return False
        if abs(stamp - self.stamps[-1]) <= _SAME_STAMP_S:  # the newest instant again: replaced
            self.entries[-1] = entry
            self.stamps[-1] = stamp
            return False
        self.pending.append(entry)
        return True

    def needs_settle(self) -> bool:
        return len(self) > 2 * self.settled_size + _SLACK

    def settle(self, window: float) -> None:
        """Merge the out-of-order arrivals (the later arrival wins an instant) and drop what left the window."""
        if self.pending:
            merged = self.entries + self.pending
            merged.sort(key=itemgetter(0))  # a sorted run plus the arrivals: Timsort merges, never re-sorts it
            kept: list[_Entry] = []
            for entry in merged:
                if kept and entry[0] - kept[-1][0] <= _SAME_STAMP_S:
                    if entry[1] > kept[-1][1]:
                        kept[-1] = entry
                else:
                    kept.append(entry)
            self.entries, self.pending = kept, []
            self.stamps = [e[0] for e in kept]
        cut = self.first_kept(window)
        if cut:
            del self.entries[:cut], self.stamps[:cut]
        self.settled_size = len(self.entries)

    def first_kept(self, window: float) -> int:
        """Index of the oldest transform inside the window (those before it wait for the next settle)."""
        return bisect.bisect_left(self.stamps, self.stamps[-1] - window)

    def parent_near(self, stamp: float, window: float) -> str:
        """The parent at ``stamp``: that of the last transform at or before it (the oldest one before them all)."""
        lo = self.first_kept(window)
        i = bisect.bisect_right(self.stamps, stamp + _SAME_STAMP_S, lo)
        return self.entries[max(i - 1, lo)][2]

    def at(self, child: str, stamp: float, max_gap: float, window: float) -> np.ndarray:
        """parent_from_child at ``stamp``: exact, or interpolated between two transforms under one parent."""
        stamps, entries = self.stamps, self.entries
        lo = self.first_kept(window)
        i = bisect.bisect_left(stamps, stamp - _SAME_STAMP_S, lo)
        if i < len(stamps) and abs(stamps[i] - stamp) <= _SAME_STAMP_S:
            return entries[i][3]
        if i == lo:
            kept = f", the oldest kept within {window:g} s of the newest" if lo else ""
            raise TransformLookupError("pose_too_old", f"{stamp:.3f} s is before the first transform "
                                       f"{_link_text(entries[lo][2], child)} ({stamps[lo]:.3f} s{kept})")
        if i == len(stamps):
            raise TransformLookupError("pose_timeout", f"{stamp:.3f} s is after the last transform "
                                       f"{_link_text(entries[-1][2], child)} ({stamps[-1]:.3f} s)")
        (t0, _, parent0, T0), (t1, _, parent1, T1) = entries[i - 1], entries[i]
        if parent0 != parent1:
            raise TransformLookupError("pose_gap", f"{_shown(child)} changes parent from {_shown(parent0)} to "
                                       f"{_shown(parent1)} between {t0:.3f} s and {t1:.3f} s, around {stamp:.3f} s")
        if t1 - t0 > max_gap + _SAME_STAMP_S:
            raise TransformLookupError("pose_gap", f"the transforms {_link_text(parent0, child)} bracketing "
                                       f"{stamp:.3f} s are {t1 - t0:.3f} s apart (max_pose_gap {max_gap} s)")
        return interpolate_pose(T0, T1, (stamp - t0) / (t1 - t0))


class _Link:
    """Everything known about one child frame's parent: a static transform, stamped ones, or both."""

    __slots__ = ("static_parent", "static", "track")

    def __init__(self) -> None:
        self.static_parent: str | None = None
        self.static: np.ndarray | None = None  # parent_from_child, valid at all times
        self.track = _Track()

    @property
    def latest_parent(self) -> str:
        """The parent going forward: that of the newest stamped transform, else the static one's."""
        return self.track.entries[-1][2] if self.track.entries else self.static_parent  # type: ignore[return-value]

    def parent_at(self, stamp: float | None, window: float) -> str:
        if stamp is None or not self.track.entries:
            return self.latest_parent
        return self.track.parent_near(stamp, window)

    def at(self, child: str, stamp: float, max_gap: float, window: float) -> np.ndarray:
        if not self.track.entries:
            return self.static  # type: ignore[return-value]
        return self.track.at(child, stamp, max_gap, window)


class TransformTree:
    """Frames and their transforms; add in any order, look up at any time (see the module docstring)."""

    def __init__(self, buffer_duration: float = DEFAULT_BUFFER_DURATION) -> None:
        """``buffer_duration``: seconds of stamped history kept behind each child's newest stamp (inf: all)."""
        if not buffer_duration > 0:  # also refuses NaN
            raise ValueError(f"buffer_duration must be > 0 seconds (inf keeps everything), got {buffer_duration!r}")
        self.buffer_duration = float(buffer_duration)
        self.refused: Counter[str] = Counter()
        self._links: dict[str, _Link] = {}
        self._parent_now: dict[str, str] = {}  # child -> _Link.latest_parent, for the walk of every structural add
        self._frames: set[str] = set()
        self._unsettled: set[str] = set()

    @property
    def frames(self) -> list[str]:
        """Every frame named by a transform the tree took, sorted."""
        return sorted(self._frames)

    @property
    def stored(self) -> int:
        """Stamped transforms held now (static ones not counted): bounded by the window, see the docstring."""
        return sum(len(link.track) for link in self._links.values())

    def add(self, parent: str, child: str, parent_from_child: np.ndarray, stamp: float = 0.0, *,
            static: bool = False) -> None:
        """One transform (the pose of ``child`` in ``parent``); a stamped one at an existing instant of that
        child replaces it. ValueError for malformed input, TransformRefusedError (counted) for one refused."""
        if not (isinstance(parent, str) and isinstance(child, str) and parent and child and parent != child):
            raise ValueError(f"a transform needs two different frame names, got {clip_repr(parent)} -> "
                             f"{clip_repr(child)}")
        T = np.array(parent_from_child, dtype=np.float64)  # a copy: the caller may reuse its array
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"transform {_link_text(parent, child)} is not a finite 4x4 matrix")
        stamp = float(stamp)
        if not math.isfinite(stamp):
            raise ValueError(f"transform {_link_text(parent, child)} has a non-finite stamp {stamp}")
        link = self._links.get(child)
        if link is None:
            link = _Link()
        elif not static and link.track.entries and stamp < link.track.newest - self.buffer_duration:
            self._refuse("old_data", f"the transform {_link_text(parent, child)} at {stamp:.3f} s is more than "
                         f"{self.buffer_duration:g} s older than the newest one ({link.track.newest:.3f} s)")
        if self._parent_now.get(child) != parent:
            self._refuse_loop(parent, child)
        self._links[child] = link
        self._frames.update((parent, child))
        if static:
            link.static_parent, link.static = parent, T
            if not link.track.entries:
                self._parent_now[child] = parent
            return
        track = link.track
        if track.add(stamp, parent, T):
            self._unsettled.add(child)
        else:
            self._parent_now[child] = parent
        if track.needs_settle():
            track.settle(self.buffer_duration)
            self._unsettled.discard(child)

    def _refuse(self, reason: str, detail: str) -> None:
        self.refused[reason] += 1
        raise TransformRefusedError(reason, detail)

    def _refuse_loop(self, parent: str, child: str) -> None:
        """Refuse ``parent -> child`` when ``child`` is above ``parent`` or the chain gets deeper than MAX_DEPTH."""
        parents, frame, depth = self._parent_now, parent, 1
        while True:
            if frame == child:
                self._refuse("cycle", f"the transform {_link_text(parent, child)} would close a loop: "
                             f"{_shown(child)} is already above {_shown(parent)}")
            above = parents.get(frame)
            if above is None:
                return
            frame, depth = above, depth + 1
            if depth > MAX_DEPTH:
                self._refuse("too_deep", f"the transform {_link_text(parent, child)} would put {_shown(child)} "
                             f"more than {MAX_DEPTH} links below its root")

    def _settle(self) -> None:
        for child in self._unsettled:
            self._links[child].track.settle(self.buffer_duration)
        self._unsettled.clear()

    def _chain(self, frame: str, stamp: float | None, stop: str | None = None) -> list[str]:
        """``frame``, its parent at ``stamp`` (None: going forward), ... up to its root or ``stop``; no_path on a
        loop or beyond MAX_DEPTH links."""
        chain, seen = [frame], {frame}
        while chain[-1] != stop and (link := self._links.get(chain[-1])) is not None:
            parent = link.parent_at(stamp, self.buffer_duration)
            when = "" if stamp is None else f" at {stamp:.3f} s"
            if parent in seen:
                raise TransformLookupError("no_path", f"the transforms above {_shown(frame)} loop back to "
                                           f"{_shown(parent)}{when}")
            if len(chain) > MAX_DEPTH:
                raise TransformLookupError("no_path", f"{_shown(frame)} is more than {MAX_DEPTH} links below "
                                           f"its root{when}")
            chain.append(parent)
            seen.add(parent)
        return chain

    def path_exists(self, target: str, source: str) -> bool:
        """Whether the frames are connected, with each child under its newest parent."""
        self._settle()
        try:
            return not set(self._chain(target, None)).isdisjoint(self._chain(source, None))
        except TransformLookupError:
            return False

    def _describe(self) -> str:
        frames = [_shown(f) for f in self.frames]
        shown = ", ".join(frames[:_FRAMES_SHOWN]) + (f", ... ({len(frames)} in all)" if len(frames) > _FRAMES_SHOWN
                                                     else "")
        return f"frames seen: {shown or '(none)'}"

    def _from_ancestor(self, chain: list[str], depth: int, stamp: float, max_gap: float) -> np.ndarray:
        """chain[depth]_from_chain[0]: the links from chain[0] up to its ancestor chain[depth], composed."""
        T = np.eye(4)
        for child in reversed(chain[:depth]):
            T = T @ self._links[child].at(child, stamp, max_gap, self.buffer_duration)
        return T

    def lookup(self, target: str, source: str, stamp: float, max_gap: float = 0.1) -> np.ndarray:
        """4x4 ``target_from_source`` at ``stamp`` (seconds); TransformLookupError when it cannot be had."""
        self._settle()
        up_source = self._chain(source, stamp, stop=target)  # tf2's order: up from the source, then the target
        up_target = [target] if up_source[-1] == target else self._chain(target, stamp, stop=source)
        in_target = {frame: i for i, frame in enumerate(up_target)}
        depth = next((i for i, frame in enumerate(up_source) if frame in in_target), None)
        if depth is None:
            raise TransformLookupError("no_path", f"no transform chain connects {clip_repr(target)} and "
                                       f"{clip_repr(source)} ({self._describe()})")
        common_from_source = self._from_ancestor(up_source, depth, stamp, max_gap)
        common_from_target = self._from_ancestor(up_target, in_target[up_source[depth]], stamp, max_gap)
        return np.linalg.inv(common_from_target) @ common_from_source

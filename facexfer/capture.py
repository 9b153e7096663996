"""Recorded facial performances: a Live Link Face CSV or MediaPipe face blendshapes, read into one form.

Two layouts are read, told apart by their header:

**Live Link Face CSV** (what Epic's iPhone app writes per take): a header
``Timecode,BlendShapeCount,EyeBlinkLeft,...`` with ARKit's 52 names in PascalCase in any order, then the
rotation columns ``HeadYaw,HeadPitch,HeadRoll,LeftEyeYaw,...,RightEyeRoll``; a row per frame, its timecode
``HH:MM:SS:FF`` or ``HH:MM:SS:FF.fff`` (frame ``FF`` of the second, and a fraction of a frame). The frame
rate is not in the file: it is the smallest of the usual rates (24, 25, 30, 48, 50, 60, 120) above every
``FF`` in it, or given. Rotations are taken as radians.

**MediaPipe face blendshapes** (what ``FaceLandmarker`` gives per frame, ``_neutral`` first and no
``tongueOut``), as a CSV whose header is ``timestamp_ms`` then the category names, or as JSON: a list of
frames (or ``{"frames": [...]}``), each ``{"timestamp_ms": t, "blendshapes": ...}`` with the blendshapes as
MediaPipe's list of categories (``category_name`` or ``categoryName``, and ``score``) or as a name -> score
object. A frame with no face (no blendshapes) is a dropped frame.
"""

from __future__ import annotations

import csv
import io
import json
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .errors import FacexferError
from .names import ARKIT

__all__ = ["Capture", "CaptureError", "read_capture", "ROTATIONS", "LIVELINK_RATES"]

#: Live Link Face's rotation columns: the head's, and each eye's (yaw, pitch, roll).
ROTATIONS = {"head": ("HeadYaw", "HeadPitch", "HeadRoll"), "left_eye": ("LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll"),
             "right_eye": ("RightEyeYaw", "RightEyePitch", "RightEyeRoll")}
#: The highest rate an animation is resampled at.
MAX_FPS = 1000.0
#: The frame rates a Live Link Face timecode may count in, smallest first.
LIVELINK_RATES = (24, 25, 30, 48, 50, 60, 120)
#: A weight above this is no overshoot of [0, 1] (those are clamped where used) but another scale.
MAX_WEIGHT = 2.0
_TIMECODE = re.compile(r"^(\d+):(\d\d):(\d\d)[:;](\d+)(?:\.(\d+))?$")


class CaptureError(FacexferError, ValueError):
    """A capture file is missing, of neither known layout, or malformed (the row and column are named)."""


@dataclass
class Capture:
    """A performance: blendshape weights and rotations per frame.

    Attributes
    ----------
    source : str
        Where it was read from.
    kind : {"livelink", "mediapipe"}
    times : (k,) ndarray of float
        Seconds from the first frame, strictly increasing.
    names : list of str
        The capture's blendshapes, under ARKit's camelCase names (``eyeBlinkLeft``).
    weights : (k, len(names)) ndarray of float
        Each frame's weights, as recorded (not clamped).
    rotations : dict of str -> (k, 3) ndarray
        ``head``, ``left_eye``, ``right_eye`` where the capture has them: yaw, pitch, roll in radians.
    fps : float
        The frame rate of the recording.
    dropped : int
        Frames missing from the recording (gaps in its timecodes, or frames without a face).
    unknown : list of str
        Columns (or categories) that are neither ARKit blendshapes nor rotations; not used.
    notes : list of str
        What was done to read it (a frame rate inferred, repeated frames skipped).
    """

    source: str
    kind: str
    times: np.ndarray
    names: list
    weights: np.ndarray
    rotations: dict = field(default_factory=dict)
    fps: float = 0.0
    dropped: int = 0
    unknown: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    @property
    def duration(self) -> float:
        """Seconds from the first frame to the last."""
        return float(self.times[-1]) if len(self.times) else 0.0

    def __repr__(self) -> str:  # a take's arrays are thousands of numbers: what it is, not all of them
        return (f"Capture({self.source!r}, {self.kind}, {len(self.times)} frames, {self.duration:.2f} s at "
                f"{self.fps:g} fps, {len(self.names)} shape{'' if len(self.names) == 1 else 's'}, rotations: {', '.join(self.rotations) or 'none'})")

    def weight(self, name: str) -> np.ndarray:
        """The weights of ARKit shape ``name`` (camelCase) per frame."""
        return self.weights[:, self.names.index(name)]

    def prepared(self, neutral_frame: int | None = None, smooth: int | None = None, fps: float | None = None,
                 start: float | None = None, end: float | None = None) -> "Capture":
        """The capture as an animation plays it: the rest frame subtracted, smoothed, cut to a time range and
        resampled, in that order (weights are clamped where they are used, not here).

        Parameters
        ----------
        neutral_frame : int, optional
            A frame at rest, counted from 0 in the frames as read (after repeated timecodes are skipped,
            before the time range): its weights are subtracted from every frame's, and every rotation is
            taken relative to its rotation.
        smooth : int, optional
            A Savitzky-Golay filter (quadratic) over this many frames (odd, at least 3).
        fps : float, optional
            Resample at this rate (linear between frames, the last frame kept); default: the frames as
            recorded.
        start, end : float, optional
            Seconds from the first frame; the result starts at 0 at ``start``.
        """
        times, W = self.times.copy(), self.weights.copy()
        dropped = self.dropped
        rot = {k: v.copy() for k, v in self.rotations.items()}
        notes = list(self.notes)
        if neutral_frame is not None:
            if isinstance(neutral_frame, bool) or not isinstance(neutral_frame, (int, np.integer)) \
                    or not 0 <= neutral_frame < len(times):
                raise CaptureError(f"{self.source}: neutral frame must be a frame number from 0 to {len(times) - 1};"
                                   f" got {neutral_frame!r}")
            k = int(neutral_frame)
            W -= W[k]
            rot = {part: _relative(v, v[k]) for part, v in rot.items()}
            notes.append(f"frame {k} (at {times[k]:.3f} s) taken as rest and subtracted")
        if smooth is not None:
            from scipy.signal import savgol_filter

            if isinstance(smooth, bool) or not isinstance(smooth, (int, np.integer)) or smooth < 3 or smooth % 2 == 0:
                raise CaptureError(f"smooth must be an odd number of frames, at least 3; got {smooth!r}")
            if len(times) >= smooth:
                W = savgol_filter(W, smooth, 2, axis=0, mode="interp")
                rot = {k: savgol_filter(v, smooth, 2, axis=0, mode="interp") for k, v in rot.items()}
                notes.append(f"smoothed over {smooth} frames (Savitzky-Golay, quadratic)")
            else:
                notes.append(f"not smoothed: {len(times)} frames, fewer than the filter's {smooth}")
        for what, value in (("start", start), ("end", end), ("fps", fps)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float, np.number))
                                      or not np.isfinite(value)):
                raise CaptureError(f"{what} must be a number; got {value!r}")
        t0 = 0.0 if start is None else float(start)
        t1 = self.duration if end is None else min(float(end), self.duration)
        if t0 < 0 or t0 > self.duration or t1 < t0 or (t1 == t0 and (start is not None or end is not None)):
            raise CaptureError(f"{self.source}: time range {t0:g}-{'' if end is None else end:g} s is not within the "
                               f"capture's 0-{self.duration:g} s (start before end, both at least 0)"
                               if end is not None else f"{self.source}: start {t0:g} s is not within the capture's "
                               f"0-{self.duration:g} s")
        if fps is not None:
            if not 0 < fps <= MAX_FPS:  # above, the keyframes of a long take fill the memory
                raise CaptureError(f"fps must be a positive number of at most {MAX_FPS:g}; got {fps!r}")
            grid = np.arange(t0, t1 + 0.5 / fps, 1.0 / fps)
            grid = grid[grid < t1 - 1e-9]
            grid = np.append(grid, t1)  # the last frame kept, not lost to the grid
            W = np.column_stack([np.interp(grid, times, W[:, j]) for j in range(W.shape[1])]) if W.shape[1] \
                else np.zeros((len(grid), 0))
            rot = {k: np.column_stack([np.interp(grid, times, v[:, j]) for j in range(3)]) for k, v in rot.items()}
            times = grid
            notes.append(f"resampled at {fps:g} fps")
        if (start is not None or end is not None) and self.kind == "livelink" and self.fps > 0:
            # the frames missing within the cut, not the whole take's (its timecodes' gaps)
            inside = self.times[(self.times >= t0 - 1e-9) & (self.times <= t1 + 1e-9)]
            dropped = int(np.sum(np.maximum(np.round(np.diff(inside) * self.fps) - 1, 0)))
        keep = (times >= t0 - 1e-9) & (times <= t1 + 1e-9)
        if not keep.any():
            raise CaptureError(f"{self.source}: no frame between {t0:g} and {t1:g} s")
        if start is not None or end is not None:
            notes.append(f"cut to {t0:g}-{t1:g} s")
        return replace(self, times=times[keep] - t0, weights=W[keep], rotations={k: v[keep] for k, v in rot.items()},
                       fps=float(fps) if fps is not None else self.fps, dropped=dropped, notes=notes)


def _relative(angles: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """Yaw, pitch, roll (k, 3) of each rotation relative to the rest one (R_rest^-1 R), in the same
    convention: yaw about up, then pitch about left, then roll about forward (intrinsic)."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("YXZ", angles)
    return (Rotation.from_euler("YXZ", rest).inv() * R).as_euler("YXZ")


def read_capture(path, fps: float | None = None) -> Capture:
    """Read a Live Link Face CSV or a MediaPipe blendshape CSV or JSON (the layouts in this module's doc).

    Parameters
    ----------
    path : str or path-like
    fps : float, optional
        The frame rate a Live Link Face timecode counts in (default: inferred from its frame numbers).

    Raises
    ------
    CaptureError
        The file cannot be read, is empty, is of neither layout (what its header was, and what was
        expected), or has a ragged row, a cell that is not a number, or timecodes that go back in time
        (each with its line and column).
    """
    from ._files import as_path

    path = as_path(path, "the capture file")
    if fps is not None and (isinstance(fps, bool) or not isinstance(fps, (int, float, np.integer, np.floating))
                            or not np.isfinite(fps) or fps <= 0):
        raise CaptureError(f"fps (the capture's frame rate) must be a positive number; got {fps!r}")
    try:
        text = path.read_text(encoding="utf-8-sig")  # a spreadsheet's byte-order mark is not part of the header
    except OSError as exc:
        raise CaptureError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise CaptureError(f"{path}: not a text file; expected a Live Link Face CSV or MediaPipe blendshapes "
                           f"(CSV or JSON)") from None
    if not text.strip():
        raise CaptureError(f"{path}: is empty; expected a Live Link Face CSV or MediaPipe blendshapes")
    return _in_scale(path, _read_text(path, text, fps))


def _in_scale(path, cap: Capture) -> Capture:
    """The capture, unless its weights are not on ARKit's 0-1 scale (clamping them would play every shape fully)."""
    if cap.weights.size and cap.weights.max() > MAX_WEIGHT:
        frame, shape = np.unravel_index(int(np.argmax(cap.weights)), cap.weights.shape)
        over = float(np.mean(cap.weights > 1))
        raise CaptureError(f"{path}: weights reach {cap.weights.max():g} ({cap.names[shape]!r} at {cap.times[frame]:.3f} "
                           f"s; {over:.0%} of them above 1); expected weights from 0 to 1 (small overshoots are "
                           f"clamped): a capture on a 0-100 scale? divide its values by 100")
    return cap


def _read_text(path, text, fps) -> Capture:
    if text.lstrip()[:1] in "[{":
        return _timed(_mediapipe_json(path, text), fps)
    # blank lines are skipped; every row keeps its line number for the messages (the header's is 1 or more)
    numbered = [(i + 1, row) for i, row in enumerate(csv.reader(io.StringIO(text))) if any(c.strip() for c in row)]
    if not numbered:
        raise CaptureError(f"{path}: has no header (only empty cells); expected a Live Link Face CSV or MediaPipe "
                           f"blendshapes")
    header = [c.strip() for c in numbered[0][1]]
    rows = _Rows([row for _, row in numbered[1:]], [line for line, _ in numbered[1:]])
    if header[:2] == ["Timecode", "BlendShapeCount"]:
        return _livelink(path, header, rows, fps)
    if header[:1] == ["timestamp_ms"]:
        return _timed(_mediapipe_csv(path, header, rows), fps)
    for sep, called in ((";", "semicolons"), ("\t", "tabs")):
        if len(header) == 1 and header[0].count(sep) >= 2:
            raise CaptureError(f"{path}: its cells are separated by {called}, not commas (header {header[0][:40]!r}...); "
                               f"expected a comma-separated Live Link Face CSV or MediaPipe blendshapes: save it as "
                               f"CSV with commas")
    raise CaptureError(f"{path}: header starts {','.join(header[:3])[:80]!r}; expected a Live Link Face CSV "
                       f"('Timecode,BlendShapeCount,EyeBlinkLeft,...') or MediaPipe blendshapes ('timestamp_ms,"
                       f"_neutral,browDownLeft,...', or JSON)")


def _arkit(name: str) -> str | None:
    """ARKit's camelCase for a PascalCase or camelCase name, or None."""
    a = name[:1].lower() + name[1:]
    return a if a in ARKIT else None


class _Rows(list):
    """A CSV's rows after its header, with the file's line number of each (``line[r]``)."""

    def __init__(self, rows, lines):
        super().__init__(rows)
        self.line = lines


def _table(path, header, rows, columns) -> np.ndarray:
    """The numeric cells of ``rows`` in ``columns`` (those used: a column that is not used may hold text, such
    as a take's notes, or nothing), or the line and column that are not numbers."""
    if not rows:
        raise CaptureError(f"{path}: has a header and no frames")
    out = np.empty((len(rows), len(columns)))
    for r, row in enumerate(rows):
        line = rows.line[r]
        if len(row) != len(header):
            raise CaptureError(f"{path}: line {line} has {len(row)} cells, the header {len(header)}")
        for j, c in enumerate(columns):
            try:
                out[r, j] = float(row[c])
            except ValueError:
                out[r, j] = np.nan
            if not np.isfinite(out[r, j]):
                raise CaptureError(f"{path}: line {line}, column {header[c]!r}: {row[c]!r} is not a finite number")
    return out


def _columns(path, header, first: int):
    """(ARKit names and their columns, complete rotations and their columns, unknown names, notes) of a header;
    a column named twice (under any spelling) is refused, since either could be the one meant; a column with
    no name (a trailing comma) is no column."""
    shapes, rot_cols, unknown, seen, notes = {}, {}, [], {}, []
    rotation_of = {n: (part, i) for part, cols in ROTATIONS.items() for i, n in enumerate(cols)}
    for c, name in enumerate(header[first:], start=first):
        if not name:
            continue
        key = _arkit(name) or name
        if key in seen:
            raise CaptureError(f"{path}: columns {seen[key] + 1} and {c + 1} are both {key!r} "
                               f"({header[seen[key]]!r}, {name!r}); expected each shape once")
        seen[key] = c
        a = _arkit(name)
        if a is not None:
            shapes[a] = c
        elif name in rotation_of:
            rot_cols.setdefault(rotation_of[name][0], [None] * 3)[rotation_of[name][1]] = c
        elif name != "_neutral":
            unknown.append(name)
    for part, cols in list(rot_cols.items()):
        if None in cols:  # a rotation without all three angles cannot be made: said, not used
            lacking = [n for n, c in zip(ROTATIONS[part], cols) if c is None]
            notes.append(f"{part.replace('_', ' ')} rotation not used: no {' or '.join(lacking)} column (it has "
                         f"{', '.join(header[c] for c in cols if c is not None)})")
            del rot_cols[part]
    return shapes, rot_cols, unknown, notes


def _timed(cap: Capture, fps) -> Capture:
    """A MediaPipe capture, whose timestamps give its times: a rate given for a timecode's count is said unused."""
    if fps is not None:
        cap.notes.append(f"fps {fps:g} not used: MediaPipe's timestamps give the frames' times (resample with the "
                         f"animation's fps)")
    return cap


def _livelink(path, header, rows, fps) -> Capture:
    shapes, rot_cols, unknown, notes = _columns(path, header, 2)
    used = [1, *shapes.values(), *(c for cols in rot_cols.values() for c in cols)]  # BlendShapeCount: a number
    table = _table(path, header, rows, used)
    at = {c: j for j, c in enumerate(used)}
    frames, days = [], 0
    for r, row in enumerate(rows):
        m = _TIMECODE.match(row[0].strip())
        if m is None:
            raise CaptureError(f"{path}: line {rows.line[r]}, column 'Timecode': {row[0]!r} is not a timecode "
                               f"HH:MM:SS:FF or HH:MM:SS:FF.fff")
        h, mi, s, ff = (int(g) for g in m.groups()[:4])
        sec = h * 3600 + mi * 60 + s
        # a time-of-day timecode past midnight: from the last minute of a day to the first of the next (any other
        # step back, a row out of place, is refused below)
        if frames and (frames[-1][0] - days) >= 24 * 3600 - 60 and sec < 60:
            days += 24 * 3600
            notes.append(f"its time-of-day timecode passes midnight at line {rows.line[r]}")
        frames.append((sec + days, ff, float("0." + m.group(5)) if m.group(5) else 0.0))
    drop = any(";" in row[0] for row in rows)
    biggest = max(f[1] for f in frames)
    if fps is None:
        rate = next((r for r in LIVELINK_RATES if r > biggest), None)
        if rate is None:
            raise CaptureError(f"{path}: timecode frame numbers reach {biggest}, above every usual rate; give the "
                               f"capture's frame rate (fps)")
        whole = max(f[0] for f in frames) > min(f[0] for f in frames)
        notes.append(f"frame rate {rate} fps, the smallest usual rate above its largest frame number ({biggest})"
                     + ("" if whole else "; the capture is shorter than a second, so this is a guess: give fps"))
    else:
        if not np.isfinite(fps) or fps <= biggest:
            raise CaptureError(f"{path}: timecode frame numbers reach {biggest}, so its rate is above {biggest} fps;"
                               f" got fps={fps!r}")
        rate = float(fps)
    if drop and rate in (30, 60):
        # SMPTE drop-frame: the count skips 2 (4 at 60) frame numbers each minute but every tenth; the real rate
        # is 30000/1001 (60000/1001)
        skip = 2 * rate // 30
        minutes = np.array([sec // 60 for sec, _, _ in frames])
        count = np.array([sec * rate + ff + frac for sec, ff, frac in frames]) - skip * (minutes - minutes // 10)
        rate = rate * 1000 / 1001
        t = count / rate
        notes.append(f"drop-frame timecode (';'): {rate:.3f} fps")
    else:
        if drop:
            notes.append(f"';' in its timecodes (drop-frame) at {rate:g} fps, which has no drop-frame count: read as "
                         f"ordinary timecodes")
        t = np.array([(sec * rate + ff + frac) / rate for sec, ff, frac in frames])
    keep = np.ones(len(t), dtype=bool)
    step = np.diff(t)
    if (step < -1e-9).any():
        r = int(np.flatnonzero(step < -1e-9)[0]) + 1
        raise CaptureError(f"{path}: line {rows.line[r]}, column 'Timecode': {rows[r][0]!r} is before the frame "
                           f"before it ({rows[r - 1][0]!r}); expected timecodes in order")
    repeated = np.flatnonzero(np.abs(step) <= 1e-9) + 1
    if len(repeated):
        keep[repeated] = False
        notes.append(f"{len(repeated)} frames repeat the timecode before them and were skipped (first at line "
                     f"{rows.line[repeated[0]]})")
    t = t[keep]
    # the frames may come faster than the timecode counts (a 60 fps take on a 30 fps timecode: its subframes
    # .000 and .500); the recording's rate is its frames' spacing
    spacing = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    if spacing > 0 and 1.0 / spacing > 1.5 * rate:
        # frames a whole number of times the timecode's rate (59.94 on a 29.97 drop-frame one), else as spaced
        k = round(1.0 / (spacing * rate))
        frames_rate = k * rate if abs(k * rate * spacing - 1) < 0.02 else 1.0 / spacing
        notes.append(f"frames every {spacing * 1000:.2f} ms: {frames_rate:.6g} fps, on a timecode counting at "
                     f"{rate:.6g} (its subframes)")
        rate = frames_rate
    dropped = int(np.sum(np.maximum(np.round(np.diff(t) * rate) - 1, 0)))
    weights = table[keep][:, [at[c] for c in shapes.values()]]
    rotations = {part: table[keep][:, [at[c] for c in cols]] for part, cols in rot_cols.items()}
    return Capture(str(path), "livelink", t - t[0], list(shapes), weights, rotations, float(rate), dropped, unknown,
                   notes)


def _mediapipe_csv(path, header, rows) -> Capture:
    shapes, _, unknown, _ = _columns(path, header, 1)
    rotation_names = {n for cols in ROTATIONS.values() for n in cols}
    unknown += [n for n in header[1:] if n in rotation_names]  # MediaPipe's has none: a column so named is unknown
    table = _table(path, header, rows, [0, *shapes.values()])
    return _mediapipe(path, table[:, 0], list(shapes), table[:, 1:], unknown, [],
                      where=lambda r: f"line {rows.line[r]}, column 'timestamp_ms'")


def _kind(x) -> str:
    """A JSON value's kind, as JSON names it: a number (5), a string ('x'), null, ..."""
    if x is None:
        return "null"
    if isinstance(x, bool):
        return f"{str(x).lower()}"
    if isinstance(x, (int, float)):
        return f"a number ({x!r})"
    if isinstance(x, str):
        return f"a string ({x[:40]!r})"
    return "an object" if isinstance(x, dict) else type(x).__name__


def _mediapipe_json(path, text) -> Capture:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CaptureError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    frames = data.get("frames") if isinstance(data, dict) else data
    if not isinstance(frames, list) or not frames:
        if isinstance(data, dict) and "frames" not in data:
            got = f"an object without 'frames' (its keys: {', '.join(map(repr, list(data)[:6]))})"
        elif isinstance(data, dict):
            got = f"'frames' holding {'an empty list' if frames == [] else _kind(frames)}"
        else:
            got = "an empty list" if frames == [] else _kind(frames)
        raise CaptureError(f"{path}: expected MediaPipe blendshapes: a list of frames (or {{\"frames\": [...]}}), "
                           f"each {{\"timestamp_ms\": t, \"blendshapes\": [...]}}; got {got}")
    names, times, values, empty, frame_of = [], [], [], 0, []
    for i, fr in enumerate(frames):
        where = f"{path}: frame {i}"
        if not isinstance(fr, dict) or "timestamp_ms" not in fr:
            raise CaptureError(f"{where}: expected an object with timestamp_ms and blendshapes; got {str(fr)[:60]!r}")
        t = fr["timestamp_ms"]
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not np.isfinite(t):
            raise CaptureError(f"{where}, timestamp_ms: {t!r} is not a number")
        scores = _scores(fr.get("blendshapes"), where)
        if not scores:
            empty += 1
            continue
        for n in scores:
            if n not in names:
                names.append(n)
        frame_of.append(i)
        times.append(float(t))
        values.append(scores)
    if not values:
        raise CaptureError(f"{path}: no frame has blendshapes (no face found in any frame)")
    for i, v in enumerate(values):
        if set(v) != set(names):
            raise CaptureError(f"{path}: a frame at {times[i]:g} ms has {len(v)} blendshapes where others have "
                               f"{len(names)} (missing {sorted(set(names) - set(v))[:3]})")
    spelled = {}
    for n in names:
        if _arkit(n) and spelled.setdefault(_arkit(n), n) != n:
            raise CaptureError(f"{path}: blendshapes {spelled[_arkit(n)]!r} and {n!r} are both {_arkit(n)!r}; "
                               f"expected each shape once")
    shapes = [n for n in names if _arkit(n)]
    unknown = [n for n in names if not _arkit(n) and n != "_neutral"]
    W = np.array([[v[n] for n in shapes] for v in values])
    notes = [f"{empty} frames without a face skipped (bridged, as dropped frames are)"] if empty else []
    return _mediapipe(path, np.array(times), [_arkit(n) for n in shapes], W, unknown, notes,
                      where=lambda r: f"frame {frame_of[r]}, timestamp_ms")


def _scores(shapes, where) -> dict:
    if isinstance(shapes, dict):
        items = list(shapes.items())
    elif isinstance(shapes, list):
        items = []
        for c in shapes:
            name = c.get("category_name", c.get("categoryName")) if isinstance(c, dict) else None
            if not isinstance(name, str):
                raise CaptureError(f"{where}: a blendshape without category_name: {str(c)[:60]!r}")
            items.append((name, c.get("score")))
    elif shapes is None:
        return {}
    else:
        raise CaptureError(f"{where}: blendshapes must be a list of categories or a name -> score object; got "
                           f"{type(shapes).__name__}")
    out = {}
    for name, score in items:
        if isinstance(score, bool) or not isinstance(score, (int, float)) or not np.isfinite(score):
            raise CaptureError(f"{where}, {name}: score {score!r} is not a number")
        out[name] = float(score)
    return out


def _mediapipe(path, t_ms, names, W, unknown, notes, where) -> Capture:
    if (np.diff(t_ms) < 0).any():
        r = int(np.flatnonzero(np.diff(t_ms) < 0)[0]) + 1
        raise CaptureError(f"{path}: {where(r)}: {t_ms[r]:g} is before the one before it ({t_ms[r - 1]:g}); "
                           f"expected timestamps in order")
    t = t_ms / 1000.0
    keep = np.r_[True, np.diff(t) > 0]
    if not keep.all():
        notes = notes + [f"{int((~keep).sum())} frames repeat the timestamp before them and were skipped"]
    t, W = t[keep], W[keep]
    step = np.median(np.diff(t)) if len(t) > 1 else 0.0
    if step > 0:  # whole-millisecond stamps of a 30 fps video step 32 to 34 ms: the mean of the regular steps
        d = np.diff(t)
        regular = np.abs(d - step) <= 0.0025  # each stamp within 1 ms, a step within 2 (and float rounding)
        if regular.any():  # else (an even count of steps, the middle two far apart) the median stands
            step = float(d[regular].mean())
    fps = 1.0 / step if step > 0 else 0.0
    if len(t) == 1:
        notes = notes + ["one frame: no frame rate"]
    dropped = int(np.sum(np.maximum(np.round(np.diff(t) / step) - 1, 0))) if step > 0 else 0  # gaps in time
    return Capture(str(path), "mediapipe", t - t[0], names, W, {}, float(fps), dropped, unknown, notes)

"""On-disk format of the per-song stage tables (Parquet), and their columns.

Arrays of any per-row shape are stored as flat fixed-size lists, with the per-row shape recorded in
the Parquet schema metadata, so a reader gets back ``(n_rows, *shape)`` numpy arrays. Every table
also carries a JSON ``meta`` dict (fps, image size, ...).

Tables and their columns (n = rows; shapes are per row):

hands.parquet (track) -- one row per decoded video frame
    frame_index int64, timestamp float64 (s, video time)
    for side in ("left", "right"), the player's left/right hand decided by geometry:
    {side}.present bool            a detection or a filled short gap
    {side}.filled bool             interpolated across a short gap (present but not detected)
    {side}.score float32           handedness/presence score of the detection (0 when absent)
    {side}.landmarks_px (21, 2)    image landmarks (u right, v down), full-resolution pixels
    {side}.landmarks_z (21,)       MediaPipe's relative landmark depth (image-width units)
    {side}.world (21, 3)           MediaPipe world landmarks (m, hand-centred)
    meta: width, height, fps, model, smoothing

fingertips.parquet (depth) -- one row per decoded video frame
    frame_index int64, timestamp float64 (s, video time)
    fingertips (10, 3) float32     piano frame (m), RoboPianist finger numbering 0-9; NaN if unknown
    valid (10,) bool
    meta: backend, stride, plane fit figures

Episode time: align chooses the episode window; episode t=0 is MIDI time ``episode_start_midi_s``
(align report) and video time ``episode_start_midi_s + offset_s``. aligned.mid is in episode time.

notes.parquet (align) -- one row per MIDI note inside the episode, in onset order
    pitch int64, onset_s float64, offset_s float64 (episode time, s), velocity int64,
    hand int64 (0 right, 1 left), finger int64 (0-9, -1 unassigned), confidence float32,
    explained bool (a tracked fingertip lies within the key's width at the onset)

trajectory.parquet (align) -- one row per control step (schema.CONTROL_RATE_HZ), episode time
    frame_index int64, timestamp float64 (episode time, s; step k is at k * dt)
    goal (89,) float32             the current step's goal (88 keys + sustain), exactly as
                                   RoboPianist's NoteTrajectory gives for aligned.mid
    fingertips (10, 3) float32     human fingertip targets, piano frame (m)
    fingering (10,) float32        1 where the finger is assigned to a key sounding at this step
    key_of_finger (10,) int64      key index 0..87 the finger plays at this step, -1 if none
    source (10,) int64             0 from video, 1 synthesized by the MIDI-only planner, 2 video
                                   interpolated across missing detections (schema.FINGERTIPS_*)
    meta: offset_s, episode_start_midi_s, dt

keyboard.json (calibrate) -- JSON, not Parquet
    homography (3, 3)       maps image [u, v, 1] on the white-key-top plane to piano frame [x, y, 1] (m)
    image_size [w, h], frame_index (frame used), method "auto" | "override"
    pitch_range [lo, hi]    MIDI pitches of the lowest and highest visible key
    keys [{pitch, black, polygon_px [[u, v], ...]}]   per visible key, image polygon of its top
    residual_px, confidence (0..1), player_side ("bottom" | "top" | "left" | "right" of the image)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pandora_data.workdir import atomic_path

_SHAPES_KEY = b"pandora.shapes"
_META_KEY = b"pandora.meta"

HAND_SIDES = ("left", "right")
NUM_LANDMARKS = 21
FINGERTIP_LANDMARKS = (4, 8, 12, 16, 20)  # MediaPipe thumb, index, middle, ring, little tips.


def write_table(path: Path | str, columns: dict[str, np.ndarray], meta: dict | None = None) -> None:
    """Writes equal-length numpy columns to Parquet atomically (multi-dim -> flat fixed lists)."""
    n = None
    arrays, names, shapes = [], [], {}
    for name, arr in columns.items():
        arr = np.asarray(arr)
        if n is None:
            n = len(arr)
        elif len(arr) != n:
            raise ValueError(f"column {name!r} has {len(arr)} rows, expected {n}")
        names.append(name)
        shapes[name] = list(arr.shape[1:])
        if arr.ndim == 1:
            arrays.append(pa.array(arr))
        else:
            flat = np.ascontiguousarray(arr).reshape(len(arr), -1)
            width = flat.shape[1]
            arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), width))
    table = pa.Table.from_arrays(arrays, names=names)
    md = {_SHAPES_KEY: json.dumps(shapes).encode(), _META_KEY: json.dumps(meta or {}).encode()}
    table = table.replace_schema_metadata(md)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")


def read_table(path: Path | str, columns: list[str] | None = None
               ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Reads a table written by :func:`write_table`; returns (columns, meta)."""
    table = pq.read_table(path, columns=columns)
    md = table.schema.metadata or {}
    shapes = json.loads(md.get(_SHAPES_KEY, b"{}"))
    meta = json.loads(md.get(_META_KEY, b"{}"))
    out: dict[str, np.ndarray] = {}
    for name in table.column_names:
        col = table.column(name).combine_chunks()
        shape = shapes.get(name, [])
        if pa.types.is_fixed_size_list(col.type):
            flat = col.flatten().to_numpy(zero_copy_only=False)
            out[name] = flat.reshape(len(col), *shape)
        else:
            out[name] = col.to_numpy(zero_copy_only=False)
    return out, meta

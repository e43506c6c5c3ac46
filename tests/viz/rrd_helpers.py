"""Read a saved .rrd back (rerun's chunk reader): rows per entity, and the values of a column."""

from collections import defaultdict
from pathlib import Path

import numpy as np


def chunks(path: Path, kind: str = "recording"):
    import rerun.chunk as ch

    reader = ch.RrdReader(path)
    stores = reader.recordings() if kind == "recording" else reader.blueprints()
    assert len(stores) == 1, f"expected one {kind} store in {path}, found {stores}"
    return reader.stream(store=stores[0]).to_chunks()


def temporal_rows(path: Path) -> dict[str, int]:
    """Entity path -> number of rows logged on the timelines (static rows not counted)."""
    rows: dict[str, int] = defaultdict(int)
    for c in chunks(path):
        if not c.is_static:
            rows[c.entity_path] += c.num_rows
    return dict(rows)


def column(path: Path, entity: str, component: str) -> tuple[np.ndarray, list]:
    """(frame_index values, component values) of an entity's temporal rows, sorted by frame."""
    frames, values = [], []
    for c in chunks(path):
        if c.entity_path == entity and not c.is_static:
            rb = c.to_record_batch()
            frames += rb.column("frame_index").to_pylist()
            values += rb.column(component).to_pylist()
    order = np.argsort(frames, kind="stable")
    return np.asarray(frames)[order], [values[i] for i in order]

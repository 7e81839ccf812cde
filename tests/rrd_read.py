"""Reading a run's Rerun recording back in tests (rerun.chunk.RrdReader, shared/reference/libraries.md)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader


def log_texts(path) -> list[str]:
    """Every TextLog line under /log."""
    texts: list[str] = []
    for chunk in RrdReader(str(path)).stream().filter(content="/log").to_chunks():
        batch = chunk.to_record_batch()
        if "TextLog:text" in batch.schema.names:
            for row in batch.column("TextLog:text").to_pylist():
                texts.extend(row)
    return texts


def scalar_series(path, entity: str) -> np.ndarray:
    """(t [s], value) rows of a Scalars entity, sorted by time (chunks without scalars skipped)."""
    rows = []
    for chunk in RrdReader(str(path)).stream().filter(content=entity).to_chunks():
        b = chunk.to_record_batch()
        if "Scalars:scalars" not in b.schema.names or "sim_time" not in b.schema.names:
            continue
        ns = b.column("sim_time").cast(pa.int64()).to_pylist()
        values = b.column("Scalars:scalars").to_pylist()
        rows.extend((t / 1e9, v[0]) for t, v in zip(ns, values, strict=True) if v)
    return np.asarray(sorted(rows)).reshape(-1, 2)


def component_rows(path, entity: str, column: str) -> list:
    """Every logged value of ``column`` (e.g. ``LineStrips3D:strips``, ``SeriesLines:names``) of
    ``entity`` itself (not its children), static rows included, in the order of the chunks."""
    out: list = []
    for chunk in RrdReader(str(path)).stream().filter(content=entity).to_chunks():
        if str(chunk.entity_path) != entity:
            continue
        b = chunk.to_record_batch()
        if column in b.schema.names:
            out.extend(v for v in b.column(column).to_pylist() if v is not None)
    return out

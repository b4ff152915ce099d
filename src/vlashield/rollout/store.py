"""An append-only episode store: per-step arrays in zarr, one row per episode in Parquet.

Layout of a store folder (readable with plain ``zarr`` and ``pyarrow``, no vla-shield needed)::

    DIR/steps.zarr/<key>       arrays of shape (total_steps, ...), chunked along steps, zstd-compressed
                               (zarr format 3 under zarr 3; format 2 under zarr 2, Python 3.10's)
    DIR/episodes.parquet       one row per episode: its metadata, ``start``/``stop`` step offsets, a crc32
    DIR/store.json             schema name and version, the config that produced the store

Episode i's steps are ``steps[key][start_i:stop_i]``. Commit protocol: an episode's arrays are written
first, then ``episodes.parquet`` is replaced atomically with the new row added. A run killed at any point
therefore leaves only committed episodes visible; on reopen, arrays are cut back to the last committed
step, so a half-written episode is redone, never duplicated.
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr

from vlashield import io
from vlashield.io import atomic_write_text

__all__ = ["EpisodeStore", "StoreError", "read_json"]

STEP_CHUNK = 256  # steps per chunk along axis 0


def _create_array(group: Any, key: str, shape: tuple[int, ...], dtype: Any, chunks: tuple[int, ...]) -> Any:
    """An empty zstd-compressed array in ``group``: zarr 3's ``create_array``, zarr 2's ``create_dataset``
    (zarr 3 needs Python >= 3.11; Python 3.10 installs zarr 2.18)."""
    if hasattr(group, "create_array"):
        return group.create_array(key, shape=shape, dtype=dtype, chunks=chunks)
    from numcodecs import Zstd

    return group.create_dataset(key, shape=shape, dtype=dtype, chunks=chunks, compressor=Zstd(level=0))


def _checksum(steps: dict[str, np.ndarray]) -> int:
    """crc32 over an episode's step arrays (sorted by key), stored per episode to detect tampering."""
    crc = 0
    for key in sorted(steps):
        crc = zlib.crc32(key.encode(), crc)
        crc = zlib.crc32(np.ascontiguousarray(steps[key]).tobytes(), crc)
    return crc


class StoreError(RuntimeError):
    """The store on disk is missing, corrupt, or was made by a different config."""


def read_json(path: Path) -> Any:
    """A store's or dataset's JSON manifest; a corrupt one is a :class:`StoreError` naming it."""
    try:
        return io.read_json(path)
    except ValueError as err:  # io names the file and the JSON error
        raise StoreError(str(err)) from err


class EpisodeStore:
    """Open (creating if needed) the store at ``path`` for ``schema``, produced by ``config``.

    Reopening a store written with a different ``config`` raises :class:`StoreError` unless
    ``allow_config_change=True`` (deliberate appends).
    """

    def __init__(
        self,
        path: str | Path,
        schema: str,
        config: dict[str, Any] | None = None,
        *,
        version: int = 1,
        allow_config_change: bool = False,
        readonly: bool = False,
    ):
        self.path = Path(path)
        self.schema, self.version, self.readonly = schema, version, readonly
        meta_path = self.path / "store.json"
        if meta_path.exists():
            meta = read_json(meta_path)
            if meta.get("schema") != schema or meta.get("version") != version:
                raise StoreError(
                    f"{self.path} holds schema {meta.get('schema')!r} v{meta.get('version')}, "
                    f"expected {schema!r} v{version}"
                )
            if not readonly and meta.get("config") != config and not allow_config_change:
                raise StoreError(
                    f"{self.path} was written with a different config; use a new folder, or pass "
                    "--append to add episodes made with this one deliberately"
                )
            self.config = meta.get("config")
        elif readonly:
            raise StoreError(f"{self.path} is not a {schema} store (no store.json)")
        else:
            self.path.mkdir(parents=True, exist_ok=True)
            atomic_write_text(meta_path, json.dumps({"schema": schema, "version": version, "config": config}))
            self.config = config
        self.steps: Any = zarr.open_group(str(self.path / "steps.zarr"), mode="r" if readonly else "a")
        self.episodes = self._read_episodes()
        self._truncate_to_committed()

    # ------------------------------------------------------------------------------------------ read
    def _read_episodes(self) -> list[dict[str, Any]]:
        table_path = self.path / "episodes.parquet"
        if not table_path.exists():
            return []
        try:
            return pq.read_table(table_path).to_pylist()
        except (pa.ArrowInvalid, OSError) as err:
            raise StoreError(f"{table_path} is corrupt or truncated ({err})") from err

    @property
    def total_steps(self) -> int:
        return int(self.episodes[-1]["stop"]) if self.episodes else 0

    def _truncate_to_committed(self) -> None:
        n = self.total_steps
        for key, arr in self.steps.arrays():
            if arr.shape[0] < n:
                raise StoreError(
                    f"{self.path}: array {key!r} has {arr.shape[0]} steps but committed episodes need {n}; "
                    "the store is corrupt"
                )
            if arr.shape[0] > n and not self.readonly:
                arr.resize((n, *arr.shape[1:]))

    def episode_steps(self, index: int, key: str) -> np.ndarray:
        row = self.episodes[index]
        return self.steps[key][row["start"] : row["stop"]]

    def verify(self) -> None:
        """Recompute every episode's checksum; raises :class:`StoreError` naming the first mismatch."""
        arrays = {key: arr[: self.total_steps] for key, arr in self.steps.arrays()}
        for row in self.episodes:
            steps = {key: value[row["start"] : row["stop"]] for key, value in arrays.items()}
            if _checksum(steps) != row["checksum"]:
                raise StoreError(
                    f"{self.path}: episode {row['episode_index']} fails its checksum; the store was modified "
                    "or corrupted after it was written"
                )

    # ----------------------------------------------------------------------------------------- write
    def append(self, steps: dict[str, np.ndarray], episode: dict[str, Any]) -> None:
        """Add one episode: ``steps`` maps keys to arrays with the same first dimension (its length)."""
        if self.readonly:
            raise StoreError(f"{self.path} was opened read-only")
        lengths = {k: len(v) for k, v in steps.items()}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"step arrays of one episode must have equal length, got {lengths}")
        length = next(iter(lengths.values()), 0)
        start = self.total_steps
        existing = dict(self.steps.arrays())
        if self.episodes and set(steps) != set(existing):
            raise ValueError(f"step keys {sorted(steps)} differ from the store's {sorted(existing)}")
        for key, value in steps.items():
            value = np.asarray(value)
            arr = existing.get(key)
            if arr is None:
                shape, chunks = (0, *value.shape[1:]), (STEP_CHUNK, *value.shape[1:])
                arr = _create_array(self.steps, key, shape, value.dtype, chunks)
            elif arr.shape[1:] != value.shape[1:] or arr.dtype != value.dtype:
                got, has = f"{value.dtype}{value.shape[1:]}", f"{arr.dtype}{arr.shape[1:]}"
                raise ValueError(f"step array {key!r}: got {got}, store has {has}")
            arr.resize((start + length, *arr.shape[1:]))
            arr[start : start + length] = value
        row = {
            **episode,
            "episode_index": len(self.episodes),
            "start": start,
            "stop": start + length,
            "checksum": _checksum(steps),
        }
        self._commit([*self.episodes, row])

    def _commit(self, rows: list[dict[str, Any]]) -> None:
        table_path = self.path / "episodes.parquet"
        tmp = table_path.with_name(".episodes.parquet.tmp")
        pq.write_table(pa.Table.from_pylist(rows), tmp)
        tmp.replace(table_path)
        self.episodes = rows

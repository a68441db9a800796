"""The match cache of the matched-pair tasks: entry keys (SHA-256 of what determines the matches) and atomic ``.npz`` entries.

A folder (``MatchedPairsConfig.match_cache``) holds the kept correspondences of every pair as
one ``.npz`` per configuration, keyed by a SHA-256 of everything that determines them
(:func:`match_cache_key`: matcher name and parameters, the matcher checkpoint's bytes, the
sequences' identity, the pair index; :func:`refined_cache_key`, for refined matches: also the
refiner checkpoint's bytes, ``max_corr`` and ``min_corr``). The key never holds the device
(``device``, or a ``device`` of ``matcher_params``) nor ``match_batch``: an entry built on the
CPU is reused on a GPU. Raw entries hold every match of the matcher (best score first) and are
cut to ``max_corr`` / ``min_corr`` on loading, so notebook 03 (raw Stage-1 matches) and the three
tasks of notebook 04 (the same matches, other ``max_corr``, refined) match each pair once; a
changed checkpoint or parameter gives a new key, never a stale entry. Files are written
atomically.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from epidiff.errors import ConfigError, DatasetError

__all__ = ["Kept", "match_cache_key", "refined_cache_key", "load_entry", "save_entry", "cached"]

#: Raw or refined kept matches: ``[(seq_index, i, j, x0, x1, scores)]``.
Kept = list[tuple[int, int, int, np.ndarray, np.ndarray, np.ndarray]]
_CACHE_VERSION = 1


def _file_sha256(path: str) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 22), b""):
                h.update(block)
    except OSError as e:
        raise ConfigError(f"match cache: cannot read checkpoint {path!r} to key the cache ({e})") from e
    return h.hexdigest()


def _sequence_identity(s: Any) -> dict[str, Any]:
    """What identifies a sequence's content cheaply: path, length, size, K, poses, first image."""
    h = hashlib.sha256(np.ascontiguousarray(s.K, np.float64).tobytes())
    if s.T_w_c is not None:
        h.update(np.ascontiguousarray(s.T_w_c, np.float64).tobytes())
    first = Path(s.left_paths[0])
    st = first.stat()
    return {
        "root": str(Path(s.root).resolve()),
        "name": s.name,
        "frames": len(s),
        "image_size": list(s.image_size),
        "geometry_sha256": h.hexdigest(),
        "first_image": [first.name, st.st_size, st.st_mtime_ns],
    }


def _sha256_json(obj: Any) -> str:
    import json

    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def _keyed_matcher_params(params: dict) -> dict:
    """``matcher_params`` without the entries that only say where the matcher runs."""
    return {k: v for k, v in params.items() if k != "device"}


def match_cache_key(cfg: Any, sequences: Sequence[tuple[Any, Any]], index: np.ndarray) -> str:
    """SHA-256 (hex) naming the cache entry of the raw matches of ``cfg`` (a ``MatchedPairsConfig``;
    module docstring; device-independent)."""
    return _sha256_json(
        {
            "version": _CACHE_VERSION,
            "matcher": cfg.matcher,
            "matcher_params": _keyed_matcher_params(cfg.matcher_params),
            "matcher_ckpt": _file_sha256(cfg.matcher_ckpt) if cfg.matcher_ckpt else None,
            "sequences": [_sequence_identity(s) for s, _ in sequences],
            "index_sha256": hashlib.sha256(np.ascontiguousarray(index, np.int64).tobytes()).hexdigest(),
        }
    )


def refined_cache_key(cfg: Any, raw_key: str) -> str:
    """SHA-256 (hex) naming the refined entry: the raw key plus the refiner's bytes and the cut."""
    return _sha256_json(
        {
            "raw": raw_key,
            "refiner_ckpt": _file_sha256(cfg.refiner_ckpt),
            "max_corr": cfg.max_corr,
            "min_corr": cfg.min_corr,
        }
    )


def load_entry(path: Path) -> Kept:
    """The kept matches stored at ``path`` (DatasetError when the file cannot be read)."""
    try:
        with np.load(path) as z:
            pairs, off = z["pairs"], z["offsets"]
            x0, x1, sc = z["x0"], z["x1"], z["scores"]
    except (OSError, ValueError, KeyError, EOFError) as e:
        raise DatasetError(
            f"{path}: unreadable match-cache entry ({type(e).__name__}: {e}); delete the file to recompute it"
        ) from e
    return [
        (int(p[0]), int(p[1]), int(p[2]), x0[a:b].copy(), x1[a:b].copy(), sc[a:b].copy())
        for p, a, b in zip(pairs, off[:-1], off[1:])
    ]


def save_entry(path: Path, kept: Kept) -> None:
    """Write ``kept`` to ``path`` atomically (``pairs``, ``offsets``, ``x0``, ``x1``, ``scores``)."""
    from epidiff.io.atomic import atomic_write

    path.parent.mkdir(parents=True, exist_ok=True)
    n = np.array([len(k[3]) for k in kept], np.int64)

    def cat(a: list, w: int) -> np.ndarray:
        return np.concatenate(a) if a else np.zeros((0, w))

    with atomic_write(path, "wb") as fh:
        np.savez(
            fh,
            pairs=np.array([k[:3] for k in kept], np.int64).reshape(-1, 3),
            offsets=np.concatenate([[0], np.cumsum(n)]),
            x0=cat([k[3] for k in kept], 2),
            x1=cat([k[4] for k in kept], 2),
            scores=np.concatenate([k[5] for k in kept]) if kept else np.zeros(0),
        )


def cached(folder: str | None, key: str | None, compute: Callable[[], Kept]) -> Kept:
    """The entry ``key`` of the cache ``folder``, computed and stored when absent (no cache: ``key`` None)."""
    if key is None:
        return compute()
    path = Path(folder) / f"{key}.npz"  # type: ignore[arg-type]
    if path.is_file():
        return load_entry(path)
    kept = compute()
    save_entry(path, kept)
    return kept

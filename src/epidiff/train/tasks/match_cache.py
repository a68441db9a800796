"""The match cache of the matched-pair tasks: entry keys (SHA-256 of what determines the matches) and atomic ``.npz`` entries.

A folder (``MatchedPairsConfig.match_cache``) holds the kept correspondences of every pair as
one ``.npz`` per configuration, keyed by a SHA-256 of everything that determines them
(:func:`match_cache_key`: matcher name, its full settings (``matcher_params`` over the
defaults of its configuration class), the network of the matcher checkpoint
(:func:`network_sha256`), the sequences' identity with the SHA-256 of the bytes of every image
the pair index reads, and the pair index; :func:`refined_cache_key`, for refined matches: also
the network of the refiner checkpoint, ``max_corr`` and ``min_corr``). A checkpoint is keyed by
the network it holds, not by its bytes: two trainings that give the same weights write files
that differ in their wall-clock history (``seconds``, ``samples_per_s``), and they give the same
matches. Hashing the image bytes, not their sizes and times, costs
about 0.3 s per 1000 KITTI-size frames read from the page cache (0.7 s on a busy machine)
each time a task opens the cache, far less than matching their pairs; an image rewritten with
its old size and modification time still gives a new key. The key never holds the device
(``device``, or a ``device`` of ``matcher_params``) nor ``match_batch``: an entry built on the
CPU is reused on a GPU. Raw entries hold every match of the matcher (best score first) and are cut to
``max_corr`` / ``min_corr`` on loading, so notebook 03 (raw Stage-1 matches) and the three
tasks of notebook 04 (the same matches, other ``max_corr``, refined) match each pair once; a
changed checkpoint, parameter or image gives a new key, never a stale entry. Each entry stores
its key and a SHA-256 of its arrays; an entry that does not load, is malformed (shapes, dtypes,
offsets, non-finite values), names another key or does not match its checksum (modified or
replaced) is named in a :class:`MatchCacheWarning`, removed and recomputed. Files are written
atomically.
"""

from __future__ import annotations

import dataclasses
import hashlib
import warnings
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from epidiff.data.reading import file_sha256
from epidiff.errors import DatasetError

__all__ = [
    "Kept",
    "MatchCacheWarning",
    "match_cache_key",
    "network_sha256",
    "refined_cache_key",
    "tree_sha256",
    "load_entry",
    "save_entry",
    "cached",
]

#: Raw or refined kept matches: ``[(seq_index, i, j, x0, x1, scores)]``.
Kept = list[tuple[int, int, int, np.ndarray, np.ndarray, np.ndarray]]
#: Version of the keys and of the entry format; a new version never reads an older entry.
_CACHE_VERSION = 2
_ARRAYS = ("pairs", "offsets", "x0", "x1", "scores")


class MatchCacheWarning(UserWarning):
    """A match-cache entry could not be used (it is named, removed and recomputed)."""


def _sequence_identity(s: Any, frames: Sequence[int]) -> dict[str, Any]:
    """What identifies a sequence's content: root, name, length, image size, K, poses, and the
    SHA-256 of the name and bytes of each left image in ``frames`` (those the matcher reads)."""
    h = hashlib.sha256(np.ascontiguousarray(s.K, np.float64).tobytes())
    if s.T_w_c is not None:
        h.update(np.ascontiguousarray(s.T_w_c, np.float64).tobytes())
    images = hashlib.sha256()
    for k in frames:
        path = Path(s.left_paths[k])
        images.update(f"{k} {path.name} {file_sha256(path, 'image')}\n".encode())
    return {
        "root": str(Path(s.root).resolve()),
        "name": s.name,
        "frames": len(s),
        "image_size": list(s.image_size),
        "geometry_sha256": h.hexdigest(),
        "images_read": len(frames),
        "images_sha256": images.hexdigest(),
    }


def _sha256_json(obj: Any) -> str:
    import json

    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


#: The entries of a checkpoint that rebuild its network (a training checkpoint's ``model``,
#: ``model_name`` and ``model_config``; a plain matcher file's ``model`` and ``config``).
_NETWORK_KEYS = ("model", "model_name", "model_config", "config")


def tree_sha256(value: Any) -> str:
    """SHA-256 (hex) of a nested value: tensors (dtype, shape and bytes), mappings (by sorted
    key), lists and tuples, and plain values by their ``repr``."""
    h = hashlib.sha256()
    _hash_value(h, value)
    return h.hexdigest()


def _hash_value(h: Any, value: Any) -> None:
    import torch

    if isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous()
        h.update(f"tensor {t.dtype} {tuple(t.shape)}\n".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(value, dict):
        for k in sorted(value, key=str):
            h.update(f"key {k!r}\n".encode())
            _hash_value(h, value[k])
    elif isinstance(value, (list, tuple)):
        h.update(f"list {len(value)}\n".encode())
        for v in value:
            _hash_value(h, v)
    else:
        h.update(f"value {value!r}\n".encode())


def network_sha256(path: str | Path, what: str = "checkpoint") -> str:
    """SHA-256 (hex) of the network a checkpoint holds: its weights (name, dtype, shape and
    bytes of every tensor) and the configuration that rebuilds it (:data:`_NETWORK_KEYS`); a
    file holding none of them (not a dict) is keyed by its bytes.

    Raises:
        DatasetError: the file cannot be read (the message names it and ``what`` it is).
    """
    import torch

    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise DatasetError(f"{path}: {what} not found") from None
    except Exception:  # noqa: BLE001 - not a torch file: its bytes are its identity
        return file_sha256(path, what)
    if not isinstance(raw, dict) or not any(k in raw for k in _NETWORK_KEYS):
        return file_sha256(path, what)
    return tree_sha256({k: raw[k] for k in _NETWORK_KEYS if k in raw})


def _keyed_matcher_params(params: dict) -> dict:
    """``matcher_params`` without the entries that only say where the matcher runs."""
    return {k: v for k, v in params.items() if k != "device"}


def _matcher_settings(cfg: Any) -> tuple[dict, str | None]:
    """``(settings, checkpoint)``: the matcher's full configuration (``matcher_params`` over the
    defaults of its configuration class, without ``device`` and ``checkpoint``) and the
    checkpoint file it reads (``matcher_ckpt``, else a ``checkpoint`` of ``matcher_params``)."""
    from epidiff.config import from_dict
    from epidiff.matchers import MATCHERS

    params = _keyed_matcher_params(cfg.matcher_params)
    ckpt = cfg.matcher_ckpt or params.get("checkpoint")
    given = {k: v for k, v in params.items() if k != "checkpoint"}
    config_cls = getattr(MATCHERS.get(cfg.matcher), "config_cls", None)
    if config_cls is None or not dataclasses.is_dataclass(config_cls):
        return given, ckpt
    full = dataclasses.asdict(from_dict(config_cls, given))
    return {k: v for k, v in full.items() if k not in ("device", "checkpoint")}, ckpt


def match_cache_key(cfg: Any, sequences: Sequence[tuple[Any, Any]], index: np.ndarray) -> str:
    """SHA-256 (hex) naming the cache entry of the raw matches of ``cfg`` (a ``MatchedPairsConfig``;
    module docstring; device-independent)."""
    rows = np.asarray(index, np.int64).reshape(-1, 3)
    settings, ckpt = _matcher_settings(cfg)
    return _sha256_json(
        {
            "version": _CACHE_VERSION,
            "matcher": cfg.matcher,
            "matcher_settings": settings,
            "matcher_ckpt": network_sha256(ckpt, "matcher checkpoint") if ckpt else None,
            "sequences": [
                _sequence_identity(s, sorted(set(rows[rows[:, 0] == si, 1:].ravel().tolist())))
                for si, (s, _) in enumerate(sequences)
            ],
            "index_sha256": hashlib.sha256(np.ascontiguousarray(rows).tobytes()).hexdigest(),
        }
    )


def refined_cache_key(cfg: Any, raw_key: str) -> str:
    """SHA-256 (hex) naming the refined entry: the raw key plus the refiner's network and the cut."""
    return _sha256_json(
        {
            "raw": raw_key,
            "refiner_ckpt": network_sha256(cfg.refiner_ckpt, "refiner checkpoint"),
            "max_corr": cfg.max_corr,
            "min_corr": cfg.min_corr,
        }
    )


def _arrays_sha256(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 (hex) of the entry's arrays: each one's name, dtype, shape and bytes."""
    h = hashlib.sha256()
    for name in _ARRAYS:
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name} {a.dtype.str} {a.shape}\n".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _check_arrays(z: dict[str, np.ndarray], key: str | None) -> None:
    """Raise ValueError saying what is wrong with the arrays of an entry."""
    stored_key, checksum = str(z["key"][()]), str(z["sha256"][()])
    if key is not None and stored_key != key:
        raise ValueError(f"it holds the entry of key {stored_key[:12]}..., not {key[:12]}...")
    pairs, off, x0, x1, sc = (z[n] for n in _ARRAYS)
    n_pairs, n = len(pairs), len(x0)
    if pairs.dtype != np.int64 or pairs.shape != (n_pairs, 3) or off.dtype != np.int64 or off.shape != (n_pairs + 1,):
        raise ValueError(f"pairs {pairs.dtype} {pairs.shape} and offsets {off.dtype} {off.shape} do not fit")
    if off[0] != 0 or off[-1] != n or np.any(np.diff(off) < 0):
        raise ValueError("its offsets do not cut its matches into pairs")
    for name, a, shape in (("x0", x0, (n, 2)), ("x1", x1, (n, 2)), ("scores", sc, (n,))):
        if a.dtype.kind != "f" or a.shape != shape:
            raise ValueError(f"{name} is {a.dtype} {a.shape}, expected float {shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} holds non-finite values")
    if _arrays_sha256(z) != checksum:
        raise ValueError("its arrays do not match its checksum (modified or replaced)")


def _read_entry(path: Path, key: str | None) -> Kept:
    """The kept matches at ``path``; OSError, ValueError, KeyError or EOFError saying what is wrong."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {n: z[n] for n in (*_ARRAYS, "key", "sha256")}
    _check_arrays(arrays, key)
    pairs, off, x0, x1, sc = (arrays[n] for n in _ARRAYS)
    return [
        (int(p[0]), int(p[1]), int(p[2]), x0[a:b].copy(), x1[a:b].copy(), sc[a:b].copy())
        for p, a, b in zip(pairs, off[:-1], off[1:])
    ]


_UNUSABLE = (OSError, ValueError, KeyError, EOFError)


def _unusable(path: Path, e: BaseException) -> str:
    return f"{path}: unusable match-cache entry ({type(e).__name__}: {e})"


def load_entry(path: Path, key: str | None = None) -> Kept:
    """The kept matches stored at ``path``, checked against its checksum (and ``key`` when given).

    Raises:
        DatasetError: the file cannot be read, is malformed, holds another key's entry or
            does not match its checksum (the message names the file and what is wrong).
    """
    try:
        return _read_entry(path, key)
    except _UNUSABLE as e:
        raise DatasetError(f"{_unusable(path, e)}; delete the file to recompute it") from e


def save_entry(path: Path, kept: Kept, key: str = "") -> None:
    """Write ``kept`` to ``path`` atomically (``pairs``, ``offsets``, ``x0``, ``x1``, ``scores``,
    the entry's ``key`` and the ``sha256`` of the five arrays)."""
    from epidiff.io.atomic_files import atomic_write

    path.parent.mkdir(parents=True, exist_ok=True)
    n = np.array([len(k[3]) for k in kept], np.int64)

    def cat(a: list, w: int) -> np.ndarray:
        return np.concatenate(a) if a else np.zeros((0, w))

    arrays = {
        "pairs": np.array([k[:3] for k in kept], np.int64).reshape(-1, 3),
        "offsets": np.concatenate([[0], np.cumsum(n)]).astype(np.int64),
        "x0": cat([k[3] for k in kept], 2),
        "x1": cat([k[4] for k in kept], 2),
        "scores": np.concatenate([k[5] for k in kept]) if kept else np.zeros(0),
    }
    with atomic_write(path, "wb") as fh:
        np.savez(fh, **arrays, key=np.array(key), sha256=np.array(_arrays_sha256(arrays)))


def cached(folder: str | None, key: str | None, compute: Callable[[], Kept]) -> Kept:
    """The entry ``key`` of the cache ``folder``, computed and stored when absent (no cache: ``key`` None).

    An unusable entry (see :func:`load_entry`) is named in a :class:`MatchCacheWarning`,
    removed and recomputed."""
    if key is None:
        return compute()
    path = Path(folder) / f"{key}.npz"  # type: ignore[arg-type]
    if path.is_file():
        try:
            return _read_entry(path, key)
        except _UNUSABLE as e:
            warnings.warn(f"{_unusable(path, e)}; removed, recomputing it", MatchCacheWarning, stacklevel=2)
            path.unlink(missing_ok=True)
    kept = compute()
    save_entry(path, kept, key)
    return kept

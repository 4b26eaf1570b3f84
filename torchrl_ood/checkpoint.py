"""Safe, atomic files of tensors plus JSON metadata.

Every artefact torchrl-ood writes (fitted detectors, shipped policies) is a safetensors file: loading it never
executes code. The metadata carries a ``kind`` (what the file holds), the package version and a SHA-256 of the
tensor bytes; a second SHA-256 covers that JSON header itself (thresholds and dimensions live there). So a
truncated, bit-flipped or foreign file is refused with a clear :class:`CheckpointError` instead of yielding
silently wrong weights or a silently wrong threshold. Writes go to a temporary file that is renamed over the
target, so a crash mid-save leaves the previous file intact; the file gets the usual permissions (``0o666``
minus the umask), not the temporary file's private ``0o600``.

Example:
    >>> import torch, tempfile, os
    >>> from torchrl_ood.checkpoint import save_tensors, load_tensors
    >>> path = os.path.join(tempfile.mkdtemp(), "x.safetensors")
    >>> save_tensors(path, {"w": torch.ones(2)}, kind="example", metadata={"note": "hi"})
    >>> tensors, meta = load_tensors(path, kind="example")
    >>> tensors["w"].tolist(), meta["note"]
    ([1.0, 1.0], 'hi')
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import secrets
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as _st_load
from safetensors.torch import save as _st_save

from torchrl_ood._version import __version__

_META_KEY = "torchrl_ood"
_HEADER_DIGEST_KEY = "torchrl_ood_sha256"  # SHA-256 of the header JSON; files written before it lack it


class CheckpointError(ValueError):
    """A file that is not a valid torchrl-ood checkpoint of the expected kind.

    Example:
        >>> from torchrl_ood import CheckpointError, PEDM
        >>> try:
        ...     PEDM.load("/nonexistent/detector.safetensors")
        ... except CheckpointError as e:
        ...     print(type(e).__name__)
        CheckpointError
    """


def _digest(tensors: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def save_tensors(path: str | os.PathLike, tensors: dict[str, torch.Tensor], kind: str, metadata: dict[str, Any]) -> None:
    """Write ``tensors`` and JSON-serialisable ``metadata`` to ``path`` atomically."""
    tensors = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    header = json.dumps({"kind": kind, "version": __version__, "sha256": _digest(tensors), "metadata": metadata})
    blob = _st_save(tensors, metadata={_META_KEY: header,
                                       _HEADER_DIGEST_KEY: hashlib.sha256(header.encode()).hexdigest()})
    with atomic_writer(path) as f:
        f.write(blob)


@contextlib.contextmanager
def atomic_writer(path: str | os.PathLike):
    """Open a temporary file beside ``path`` for binary writing; on success fsync it and rename it over ``path``.

    A crash or exception mid-write leaves the previous ``path`` intact (and removes the temporary file).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # not mkstemp: its files are private (0o600), and os.replace would carry that mode over to the checkpoint
    tmp = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp"
    fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "w+b") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_tensors(path: str | os.PathLike, kind: str | None = None) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read a file written by :func:`save_tensors`; verify its kind and checksum. Returns ``(tensors, metadata)``."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    data = path.read_bytes()
    try:
        tensors = _st_load(data)
        # safetensors layout: 8-byte little-endian header length, then the JSON header with "__metadata__".
        header_len = int.from_bytes(data[:8], "little")
        file_meta = json.loads(data[8 : 8 + header_len]).get("__metadata__") or {}
    except (SafetensorError, ValueError, OSError, RuntimeError) as e:
        raise CheckpointError(f"{path}: not a readable safetensors file (truncated or corrupted?): {e}") from None
    raw = file_meta.get(_META_KEY)
    if raw is None:
        raise CheckpointError(f"{path}: a safetensors file, but not written by torchrl-ood (no {_META_KEY!r} header)")
    header_digest = file_meta.get(_HEADER_DIGEST_KEY)
    if set(file_meta) - {_META_KEY, _HEADER_DIGEST_KEY}:  # e.g. a bit flip in the digest entry's name
        raise CheckpointError(f"{path}: corrupted torchrl-ood header: unexpected entries {sorted(file_meta)}")
    if header_digest is not None and hashlib.sha256(raw.encode()).hexdigest() != header_digest:
        raise CheckpointError(f"{path}: checksum mismatch, the metadata (threshold, dimensions, ...) was modified "
                              "or corrupted")
    try:
        header = json.loads(raw)
        file_kind, digest, metadata = header["kind"], header["sha256"], header["metadata"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise CheckpointError(f"{path}: corrupted torchrl-ood header: {e}") from None
    if kind is not None and file_kind != kind:
        raise CheckpointError(f"{path}: holds a {file_kind!r}, expected a {kind!r}")
    if _digest(tensors) != digest:
        raise CheckpointError(f"{path}: checksum mismatch, the tensor data was modified or corrupted")
    metadata = dict(metadata)
    metadata.setdefault("version", header.get("version"))
    return tensors, metadata

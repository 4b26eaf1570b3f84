"""Safe, atomic files of tensors plus JSON metadata: the one file format of torchrl-ood.

Every artefact torchrl-ood writes for later loading — fitted detectors, shipped policies, TD3 training
checkpoints, the benchmark's stored episodes — is a safetensors file written here: loading it never executes
code. Its JSON header carries a ``kind`` (what the file holds), the package version, a SHA-256 of the tensor
bytes and the metadata; a second SHA-256, of that header, sits beside it. A truncated, bit-flipped, edited or
foreign file is refused with a :class:`CheckpointError`. Writes go to a temporary file beside the target that
is fsynced and renamed over it, so a crash mid-save leaves the previous file intact. Nested state (optimizer
and replay contents, counters, RNG) goes through :func:`save_state` / :func:`load_state`: its tensors are
stored by name, everything else as JSON. Where the format comes from and what reads the files of older
versions: docs/hardening.md.

Example:
    >>> import torch, tempfile, os
    >>> from torchrl_ood.checkpoint import save_state, load_state
    >>> path = os.path.join(tempfile.mkdtemp(), "x.safetensors")
    >>> save_state(path, {"w": torch.ones(2), "step": 3, "opt": {0: {"lr": 1e-3}}}, kind="example")
    >>> state = load_state(path, kind="example")
    >>> state["w"].tolist(), state["step"], state["opt"][0]["lr"]
    ([1.0, 1.0], 3, 0.001)
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import secrets
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from torchrl_ood._version import __version__

_META_KEY = "torchrl_ood"
_HEADER_DIGEST_KEY = "torchrl_ood_sha256"  # SHA-256 of the header JSON
_TENSOR, _TUPLE, _ITEMS = "__tensor__", "__tuple__", "__items__"  # markers of the JSON tree of save_state
# The previous TD3 checkpoint: torch.save's zip, then this marker and the SHA-256 of the zip (or nothing).
_LEGACY_DIGEST_MARKER = b"TORCHRL-OOD-SHA256"
_ZIP_END = b"PK\x05\x06"  # a zip's end-of-central-directory record: 22 bytes from the end of a plain torch.save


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
        t = tensors[name]
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy())
    return h.hexdigest()


def _unshared(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Contiguous CPU tensors, each with its own storage (safetensors refuses tensors that share memory)."""
    out, storages = {}, set()
    for name, t in tensors.items():
        t = t.detach().cpu().contiguous()
        ptr = t.untyped_storage().data_ptr()
        out[name] = t.clone() if ptr in storages else t
        storages.add(ptr)
    return out


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path to write (in a fresh folder ``.NAME.<random>.tmp`` beside ``path``); on success fsync
    it and rename it over ``path``.

    A crash or exception mid-write leaves the previous ``path`` intact (an exception also removes the temporary
    folder; a killed process leaves it, and nothing reads it). The folder also holds the temporary files of
    writers that make their own (safetensors' ``save_file`` does). The file gets the usual permissions (``0o666``
    minus the umask).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    folder = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp"
    folder.mkdir()
    tmp = folder / path.name
    # not mkstemp: its files are private (0o600), and os.replace would carry that mode over to the checkpoint
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    mode = tmp.stat().st_mode & 0o777  # 0o666 minus the umask
    try:
        yield tmp
        os.chmod(tmp, mode)  # a writer that replaces the file (safetensors' save_file does) leaves it 0o600
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


@contextlib.contextmanager
def atomic_writer(path: str | os.PathLike):
    """Like :func:`atomic_path`, as a binary file object open for writing (and reading back)."""
    with atomic_path(path) as tmp, open(tmp, "w+b") as f:
        yield f


def save_tensors(path: str | os.PathLike, tensors: dict[str, torch.Tensor], kind: str, metadata: dict[str, Any]) -> None:
    """Write ``tensors`` and JSON-serialisable ``metadata`` to ``path`` atomically."""
    tensors = _unshared(tensors)
    header = json.dumps({"kind": kind, "version": __version__, "sha256": _digest(tensors), "metadata": metadata})
    file_meta = {_META_KEY: header, _HEADER_DIGEST_KEY: hashlib.sha256(header.encode()).hexdigest()}
    with atomic_path(path) as tmp:
        save_file(tensors, tmp, metadata=file_meta)


def _read_header(path: Path) -> dict:
    """The checked JSON header of a torchrl-ood safetensors file (before its tensors are read)."""
    try:
        with open(path, "rb") as f:
            header_len = int.from_bytes(f.read(8), "little")
            if header_len > 100_000_000:
                raise ValueError(f"header length {header_len}")
            file_meta = json.loads(f.read(header_len)).get("__metadata__") or {}
    except (ValueError, OSError, AttributeError) as e:
        raise CheckpointError(f"{path}: not a readable safetensors file (truncated or corrupted?): {e}") from None
    raw = file_meta.get(_META_KEY)
    if raw is None:
        raise CheckpointError(f"{path}: a safetensors file, but not written by torchrl-ood (no {_META_KEY!r} header)")
    if set(file_meta) != {_META_KEY, _HEADER_DIGEST_KEY}:
        raise CheckpointError(f"{path}: no header checksum, or unexpected header entries {sorted(file_meta)}: "
                              "corrupted, or written before torchrl-ood checked headers (save it again)")
    if hashlib.sha256(raw.encode()).hexdigest() != file_meta[_HEADER_DIGEST_KEY]:
        raise CheckpointError(f"{path}: checksum mismatch, the metadata (threshold, dimensions, ...) was modified "
                              "or corrupted")
    try:
        header = json.loads(raw)
        if not all(isinstance(header[k], t) for k, t in (("kind", str), ("sha256", str), ("metadata", dict))):
            raise TypeError("kind, sha256 or metadata of the wrong type")
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise CheckpointError(f"{path}: corrupted torchrl-ood header: {e}") from None
    return header


def load_tensors(path: str | os.PathLike, kind: str | None = None) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read a file written by :func:`save_tensors`; verify its kind and checksums. Returns ``(tensors, metadata)``."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    header = _read_header(path)
    if kind is not None and header["kind"] != kind:
        raise CheckpointError(f"{path}: holds a {header['kind']!r}, expected a {kind!r}")
    try:
        tensors = load_file(path)
    except (SafetensorError, ValueError, OSError, RuntimeError) as e:
        raise CheckpointError(f"{path}: not a readable safetensors file (truncated or corrupted?): {e}") from None
    if _digest(tensors) != header["sha256"]:
        raise CheckpointError(f"{path}: checksum mismatch, the tensor data was modified or corrupted")
    metadata = dict(header["metadata"])
    metadata.setdefault("version", header.get("version"))
    return tensors, metadata


# ----------------------------------------------------------------------------------------------- nested state
def _encode(value: Any, path: tuple[str, ...], tensors: dict[str, torch.Tensor]) -> Any:
    """The JSON tree of ``value``; its tensors go into ``tensors`` under their path."""
    where = "/".join(path)
    if isinstance(value, torch.Tensor):
        name, n = where or ".", 0
        while name in tensors:  # e.g. keys 0 and "0" of one dict
            n += 1
            name = f"{where}#{n}"
        tensors[name] = value
        return {_TENSOR: name}
    if isinstance(value, Mapping):
        if all(isinstance(k, str) for k in value) and not {_TENSOR, _TUPLE, _ITEMS} & set(value):
            return {k: _encode(v, (*path, k), tensors) for k, v in value.items()}
        bad = [k for k in value if not isinstance(k, (str, int))]
        if bad:
            raise TypeError(f"cannot store the key {bad[0]!r} at {where or '/'}: dict keys must be str or int")
        return {_ITEMS: [[k, _encode(v, (*path, str(k)), tensors)] for k, v in value.items()]}
    if isinstance(value, (list, tuple)):
        items = [_encode(v, (*path, str(i)), tensors) for i, v in enumerate(value)]
        return {_TUPLE: items} if isinstance(value, tuple) else items
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"cannot store a {type(value).__name__} at {where or '/'}: only tensors, dicts, lists, tuples "
                    "and JSON scalars")


def _decode(node: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(node, list):
        return [_decode(v, tensors) for v in node]
    if not isinstance(node, dict):
        return node
    if _TENSOR in node:
        return tensors[node[_TENSOR]]
    if _TUPLE in node:
        return tuple(_decode(v, tensors) for v in node[_TUPLE])
    if _ITEMS in node:
        return {k: _decode(v, tensors) for k, v in node[_ITEMS]}
    return {k: _decode(v, tensors) for k, v in node.items()}


def save_state(path: str | os.PathLike, state: Mapping[str, Any], kind: str) -> None:
    """Write a nested dict of tensors, dicts (str or int keys), lists, tuples and JSON scalars atomically.

    Tensors are stored under their path in ``state`` (``"actor_opt/state/0/exp_avg"``), the rest as a JSON tree;
    :func:`load_state` returns an equal structure (int keys and tuples included). Raises ``TypeError`` naming the
    path of anything else (a module, a numpy array, ...).
    """
    tensors: dict[str, torch.Tensor] = {}
    tree = _encode(state, (), tensors)
    save_tensors(path, tensors, kind=kind, metadata={"state": tree})


def load_state(path: str | os.PathLike, kind: str | None = None) -> dict[str, Any]:
    """Read a file written by :func:`save_state` (checksums and ``kind`` verified, see :func:`load_tensors`)."""
    tensors, metadata = load_tensors(path, kind)
    try:
        state = _decode(metadata["state"], tensors)
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: not a torchrl-ood state file (no or a broken state tree: {e})") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: not a torchrl-ood state file (its state is a {type(state).__name__})")
    return state


def load_legacy_torch(path: str | os.PathLike) -> Any:
    """Read a ``torch.save`` file of an earlier torchrl-ood (a TD3 ``checkpoint.pt``, a benchmark ``episodes/*.pt``).

    Read with ``torch.load(weights_only=True)``, which unpickles only tensors and plain containers (never
    arbitrary objects); a SHA-256 trailer, where the writer added one, is verified. Nothing writes this format
    any more.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    data = path.read_bytes()
    if data[-22:-18] != _ZIP_END:  # not a plain torch.save zip: the SHA-256 trailer must be there and match
        body, marker, digest = data[:-50], data[-50:-32], data[-32:]
        if marker != _LEGACY_DIGEST_MARKER:
            raise CheckpointError(f"{path}: not a torchrl-ood checkpoint (truncated or corrupted?)")
        if hashlib.sha256(body).digest() != digest:
            raise CheckpointError(f"{path}: checksum mismatch, the checkpoint was modified or corrupted")
        data = body
    try:
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, a pickle of anything but tensors and containers, ...
        raise CheckpointError(f"{path}: not a readable torch checkpoint (truncated, corrupted or foreign?): "
                              f"{e}") from None

"""Checkpoint safety (issue 10): truncated, bit-flipped and pickle-payload files are refused with a clear
``CheckpointError`` and execute nothing (detector files, policy files, TD3 training checkpoints); writes are atomic,
checked by SIGKILLing a writer process mid-save over and over.
"""
import hashlib
import io
import json
import multiprocessing
import os
import pickle
import random
import signal
import time
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchrl_ood import PEDM, CheckpointError, OODDetector
from torchrl_ood.benchmark.store import RunStore
from torchrl_ood.checkpoint import load_tensors, save_state, save_tensors
from torchrl_ood.envs import make_env
from torchrl_ood.trainers import load_policy
from torchrl_ood.trainers.config import TD3Config
from torchrl_ood.trainers.networks import build_actor
from torchrl_ood.trainers.evaluation import export_actor
from torchrl_ood.trainers.resume import load_checkpoint

def _legacy_torch_save(obj, path: Path) -> None:
    """The TD3 checkpoint writer before issue 21 (torch.save + marker + SHA-256 of the zip), to test reading it."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    body = buffer.getvalue()
    path.write_bytes(body + b"TORCHRL-OOD-SHA256" + hashlib.sha256(body).digest())


FLIPS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


# ------------------------------------------------------------------------------------------------------ the three kinds
@pytest.fixture(scope="module")
def files(tmp_path_factory, fitted_pedm):
    """A good file of each kind and the function that loads it."""
    root = tmp_path_factory.mktemp("good")
    fitted_pedm.save(root / "detector.safetensors")
    actor = build_actor(4, 1, (8,), torch.tensor([-3.0]), torch.tensor([3.0]))
    export_actor(root / "actor.safetensors", actor.state_dict(), TD3Config(hidden_sizes=(8,)), 4, 1)
    state = {"frames": 1234, "actor": actor.state_dict(), "buffer": {"observation": torch.randn(500, 4)}}
    save_state(root / "checkpoint.safetensors", state, kind="td3-training")
    _legacy_torch_save({"kind": "td3-training", **state}, root / "checkpoint.pt")
    env = make_env("cartpole")
    return {
        "detector": (root / "detector.safetensors", OODDetector.load),
        "policy": (root / "actor.safetensors", lambda p: load_policy(path=p, env=env)),
        "trainer": (root / "checkpoint.safetensors", load_checkpoint),
        "trainer-legacy": (root / "checkpoint.pt", load_checkpoint),
    }


KINDS = ["detector", "policy", "trainer", "trainer-legacy"]


@pytest.mark.parametrize("kind", KINDS)
def test_good_files_load(files, kind):
    path, load = files[kind]
    assert load(path) is not None


@pytest.mark.parametrize("kind", KINDS)
@FLIPS
@given(fraction=st.floats(0.0, 0.9999))
def test_truncated_files_are_refused(files, kind, fraction, tmp_path):
    path, load = files[kind]
    data = path.read_bytes()
    bad = tmp_path / path.name
    bad.write_bytes(data[: int(fraction * len(data))])
    with pytest.raises(CheckpointError, match="truncated|corrupted|checksum|not a"):
        load(bad)


@pytest.mark.parametrize("kind", KINDS)
@FLIPS
@given(position=st.floats(0.0, 0.9999), bit=st.integers(0, 7))
def test_bit_flipped_files_are_refused(files, kind, position, bit, tmp_path):
    """One flipped bit anywhere (header, metadata, weights, replay buffer, checksum) is refused."""
    path, load = files[kind]
    data = bytearray(path.read_bytes())
    data[int(position * len(data))] ^= 1 << bit
    bad = tmp_path / path.name
    bad.write_bytes(bytes(data))
    with pytest.raises(CheckpointError):
        load(bad)


def test_every_bit_flip_of_a_detector_header_is_refused(tmp_path, pendulum_data):
    """Every byte of the JSON header (where the threshold and the dimensions live), not just a sample; one bit per
    byte, cycling through the eight positions, to keep it fast."""
    detector = PEDM.fit(pendulum_data, hidden=(4,), members=1, max_epochs=1, particles=2, progress=False)
    detector.threshold_ = 0.25
    detector.save(tmp_path / "d.safetensors")
    data = (tmp_path / "d.safetensors").read_bytes()
    header_end = 8 + int.from_bytes(data[:8], "little")
    accepted = []
    for i in range(header_end):
        flipped = bytearray(data)
        flipped[i] ^= 1 << (i % 8)
        try:
            load_tensors_bytes(tmp_path / "f.safetensors", bytes(flipped))
        except CheckpointError:
            continue
        accepted.append(i)
    assert not accepted, f"bit flips at {accepted[:5]} loaded silently"


def load_tensors_bytes(path: Path, data: bytes):
    path.write_bytes(data)
    return load_tensors(path, kind="ood-detector")


def test_regression_metadata_bit_flip_changed_the_threshold_silently(tmp_path, fitted_pedm):
    """Bug found here: the checksum covered the tensors only, so 0.25 -> 0.35 in the header loaded fine."""
    fitted_pedm_copy = OODDetector.load(_saved(fitted_pedm, tmp_path / "a.safetensors"))
    fitted_pedm_copy.threshold_ = 0.25
    path = _saved(fitted_pedm_copy, tmp_path / "b.safetensors")
    data = path.read_bytes()
    assert data.count(b'"threshold\\": 0.25') == 1
    path.write_bytes(data.replace(b'"threshold\\": 0.25', b'"threshold\\": 0.35'))
    with pytest.raises(CheckpointError, match="metadata .* modified or corrupted"):
        OODDetector.load(path)


def test_regression_trainer_checkpoint_bit_flip_loaded_silently(tmp_path):
    """Bug found here: torch's zip reader checks no CRC, so a flipped weight bit resumed a run with wrong weights."""
    path = tmp_path / "checkpoint.pt"
    _legacy_torch_save({"kind": "td3-training", "w": torch.zeros(256)}, path)
    data = bytearray(path.read_bytes())
    data[data.index(bytes(64)) + 8] ^= 0x40  # a bit inside the zeros of "w"
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_checkpoint(path)


def test_legacy_trainer_checkpoint_without_digest_still_loads(tmp_path):
    """Checkpoints written before the digest (plain torch.save) keep loading, so running trainings can resume."""
    torch.save({"kind": "td3-training", "frames": 7}, tmp_path / "checkpoint.pt")
    assert load_checkpoint(tmp_path / "checkpoint.pt")["frames"] == 7


def _rewritten(path: Path, dest: Path, edit, header_digest: bool = True) -> Path:
    """``path`` written again with its metadata edited by ``edit(meta)``; without the header digest if asked."""
    from safetensors.torch import save_file

    from torchrl_ood import checkpoint

    tensors, meta = load_tensors(path)
    edit(meta)
    save_tensors(dest, tensors, kind="ood-detector", metadata=meta)
    if not header_digest:
        data = dest.read_bytes()
        header = json.loads(data[8 : 8 + int.from_bytes(data[:8], "little")])["__metadata__"]
        save_file(load_tensors(dest)[0], dest, metadata={checkpoint._META_KEY: header[checkpoint._META_KEY]})
    return dest


def test_detector_file_without_header_digest_is_refused(tmp_path, fitted_pedm):
    """Issue 16: a file without the header digest loaded unchecked, so an edited threshold or parameters went
    through. Mutation caught: accepting a header without its digest (as before)."""
    good = _saved(fitted_pedm, tmp_path / "d.safetensors")
    bad = _rewritten(good, tmp_path / "nodigest.safetensors", lambda meta: None, header_digest=False)
    with pytest.raises(CheckpointError, match="no header checksum"):
        OODDetector.load(bad)


@pytest.mark.parametrize("threshold", [float("nan"), float("inf"), "0.3", True])
def test_edited_threshold_is_refused(tmp_path, fitted_pedm, threshold):
    """A threshold that is not None or a finite number is refused at load (a NaN one never flags), even in a file
    whose checksums match. Mutation caught: ``load`` taking ``meta["threshold"]`` as it is."""
    bad = _rewritten(_saved(fitted_pedm, tmp_path / "d.safetensors"), tmp_path / "t.safetensors",
                     lambda meta: meta.update(threshold=threshold))
    with pytest.raises(CheckpointError, match="threshold must be None or a finite number"):
        OODDetector.load(bad)
    detector = OODDetector.load(_saved(fitted_pedm, tmp_path / "d.safetensors"))
    detector.threshold_ = float("nan")
    with pytest.raises(ValueError, match="threshold must be None or a finite number"):
        detector.save(tmp_path / "nan.safetensors")


@pytest.mark.parametrize("params", [{"bogus": 1}, {"members": 0}, ["not", "a", "dict"]])
def test_edited_parameters_raise_checkpoint_error(tmp_path, fitted_pedm, params):
    """Unknown, invalid or malformed constructor parameters are a ``CheckpointError`` naming the file (they were a
    ``TypeError`` from the constructor). Mutation caught: calling ``klass(**params)`` outside the ``try``."""
    def edit(meta):
        meta["params"] = {**meta["params"], **params} if isinstance(params, dict) else params

    bad = _rewritten(_saved(fitted_pedm, tmp_path / "d.safetensors"), tmp_path / "p.safetensors", edit)
    with pytest.raises(CheckpointError, match="invalid PEDM metadata"):
        OODDetector.load(bad)


def test_regression_checkpoints_are_not_private_files(tmp_path, fitted_pedm):
    """Bug found here: mkstemp's 0o600 was carried over by os.replace, so shipped policy files were unreadable
    for other users of a shared install."""
    path = _saved(fitted_pedm, tmp_path / "d.safetensors")
    umask = os.umask(0o022)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


def _saved(detector, path):
    detector.save(path)
    return path


def test_wrong_kind_and_foreign_safetensors_are_refused(files, tmp_path):
    from safetensors.torch import save_file

    with pytest.raises(CheckpointError, match="holds a 'td3-actor', expected a 'ood-detector'"):
        OODDetector.load(files["policy"][0])
    save_file({"w": torch.ones(3)}, tmp_path / "foreign.safetensors")
    with pytest.raises(CheckpointError, match="not written by torchrl-ood"):
        OODDetector.load(tmp_path / "foreign.safetensors")
    with pytest.raises(CheckpointError, match="no such"):
        OODDetector.load(tmp_path / "missing.safetensors")


# ------------------------------------------------------------------------------------------------------ pickle payloads
class _Payload:
    """Unpickling this creates a directory: the evidence that a loader executed code."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.mkdir, (self.marker,)


@pytest.mark.parametrize("writer", ["pickle", "torch.save"])
def test_pickle_payloads_are_refused_and_execute_nothing(tmp_path, writer):
    marker = tmp_path / "executed"
    obj = {"kind": "td3-training", "evil": _Payload(marker), "w": torch.ones(2)}
    env = make_env("cartpole")
    loaders = {"detector.safetensors": OODDetector.load, "actor.safetensors": lambda p: load_policy(path=p, env=env),
               "checkpoint.pt": load_checkpoint, "checkpoint.safetensors": load_checkpoint,
               "raw.safetensors": load_tensors}
    for name, load in loaders.items():
        path = tmp_path / name
        with open(path, "wb") as f:
            pickle.dump(obj, f) if writer == "pickle" else torch.save(obj, f)
        with pytest.raises(CheckpointError):
            load(path)
    store = RunStore(tmp_path / "run")
    path = store.episodes_path("cartpole", "nominal")
    path.parent.mkdir(parents=True)
    for name in (path, path.with_suffix(".pt")):  # this version's episode file, then an earlier version's
        with open(name, "wb") as f:
            pickle.dump(obj, f) if writer == "pickle" else torch.save(obj, f)
        with pytest.raises(CheckpointError):  # was pickle.UnpicklingError from torch.load before issue 21
            store.read_episodes("cartpole", "nominal")
        name.unlink()
    assert not marker.exists(), "a loader executed the pickle payload"


# ------------------------------------------------------------------------------------------------------ killed writers
_BIG = 8_000_000  # float32 values per tensor (32 MB): a save takes a good fraction of a second here


def _write_forever(kind: str, path: str, ready) -> None:
    torch.set_num_threads(1)
    i = 0
    while True:
        i += 1
        tensors = {"w": torch.full((_BIG,), float(i)), "v": torch.arange(1000) * i}
        if kind == "tensors":
            save_tensors(path, tensors, kind="kill-test", metadata={"i": i})
        else:
            save_state(path, {"i": i, **tensors}, kind="td3-training")
        ready.set()


def _load_consistent(kind: str, path: Path) -> int:
    """Load ``path`` (any error fails the test) and check it is one complete write; returns its write index."""
    if kind == "tensors":
        tensors, meta = load_tensors(path, kind="kill-test")
        i = meta["i"]
    else:
        tensors = load_checkpoint(path)
        i = tensors["i"]
    assert torch.equal(tensors["w"], torch.full((_BIG,), float(i)))
    assert torch.equal(tensors["v"], torch.arange(1000) * i)
    return i


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["tensors", "trainer"])
def test_sigkilled_writer_never_leaves_a_broken_checkpoint(tmp_path, kind, monkeypatch):
    """SIGKILL a writer that keeps saving over a good file, 12 times (half at random times, half just after it
    opened its temporary file): the file always loads intact, and the temporary files a killed write leaves behind
    are never taken for a checkpoint."""
    name = "model.safetensors" if kind == "tensors" else "checkpoint.safetensors"
    path = tmp_path / name
    if kind == "tensors":
        save_tensors(path, {"w": torch.zeros(_BIG), "v": torch.zeros(1000, dtype=torch.long)}, "kill-test", {"i": 0})
    else:
        save_state(path, {"i": 0, "w": torch.zeros(_BIG), "v": torch.zeros(1000, dtype=torch.long)},
                   kind="td3-training")
    ctx = multiprocessing.get_context("fork")
    rng = random.Random(0)
    kills = mid_write = 0
    seen = {0}
    while kills < 12:
        before = set(os.listdir(tmp_path))
        ready = ctx.Event()
        writer = ctx.Process(target=_write_forever, args=(kind, str(path), ready), daemon=True)
        writer.start()
        if kills % 2:  # at a random time
            time.sleep(rng.uniform(0.05, 1.5))
        else:  # as soon as a new temporary file appears, i.e. while the bytes are being written
            deadline = time.monotonic() + 20
            while not set(os.listdir(tmp_path)) - before and time.monotonic() < deadline:
                time.sleep(0.001)
            time.sleep(rng.uniform(0.0, 0.01))
        os.kill(writer.pid, signal.SIGKILL)
        writer.join(10)
        kills += 1
        mid_write += bool(set(os.listdir(tmp_path)) - before)
        seen.add(_load_consistent(kind, path))
    leftovers = [p for p in tmp_path.iterdir() if p.name != name]
    print(f"{kind}: {kills} SIGKILLs, {mid_write} mid-write, {len(seen) - 1} distinct complete writes seen, "
          f"{len(leftovers)} temporary files left")  # the figures of docs/hardening.md (pytest -s)
    assert mid_write >= 3, f"only {mid_write} of {kills} kills landed mid-write"
    assert all(p.name.startswith(f".{name}.") and p.name.endswith(".tmp") for p in leftovers)
    # what globs for checkpoints never picks a leftover: shipped policies, run-store cells
    assert sorted(p.name for p in tmp_path.glob("*.safetensors")) == [name]
    if kind == "tensors":
        import torchrl_ood.trainers.loader as loader

        monkeypatch.setattr(loader, "POLICY_DIR", tmp_path)  # shipped_policies globs POLICY_DIR/*.safetensors
        assert loader.shipped_policies() == ["model"]

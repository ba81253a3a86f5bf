"""Seeded fuzz suite of the log reader (issue 9).

A small log written by ``write_log`` (gzip + shuffle + fletcher32) is mutated
a few hundred times: random byte flips, zero-fills of random ranges,
truncations, and structural mutations made with h5py (deleted, renamed and
replaced objects, wrong dtypes, wrong shapes, wrong attribute types, link
cycles).  Every mutant is read in-process with ``read_log``:

- it must either be accepted or raise :class:`LogFormatError` (one line,
  naming the file) -- no other exception;
- it must end within :data:`PER_MUTANT_S` (the reader's own guard bounds
  the only known hang, see ``data/_heapguard.py``; a ``faulthandler`` alarm
  kills the run with a traceback rather than letting CI hang on a new one);
- **no silent corruption**: a byte mutant that changed any byte of a stored
  chunk (the only bytes of the file covered by a checksum: fletcher32 over
  each chunk) and is accepted must read *exactly* the original arrays.  A
  byte mutant that changed only other bytes -- object headers, B-tree and heap
  metadata, free space, padding -- may be accepted with different metadata
  (format 1.x files use HDF5's version-0/1 metadata, which has no checksum:
  e.g. a flipped bit of ``length_m`` or of the ``tissue`` string cannot be
  detected by any reader); those are counted, not failed.

Decision rule in short: the mutated byte range is intersected with the byte
ranges of all chunks (from ``get_chunk_info``) *before* the mutation; a
non-empty intersection where the bytes really changed means "checksummed data
touched", and then acceptance requires bit-for-bit equal arrays.
"""

from __future__ import annotations

import faulthandler
import shutil
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest

from needlefuse.data import (
    ExperimentLog,
    InsertionProtocol,
    LogFormatError,
    read_log,
    simulate_log,
    write_log,
)

SEED = 20240909
N_FLIPS = 110
N_ZEROS = 80
N_TRUNCATIONS = 20
#: Wall-time limit of one read (s); the heap probe alone may take 5 s.
PER_MUTANT_S = 10.0
#: Hard guard: the whole process is killed with a traceback after this (s).
HARD_LIMIT_S = 60.0

pytestmark = pytest.mark.slow


# ---------------------------------------------------------------------------
# the original
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def original(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, ExperimentLog, list[range]]:
    log = simulate_log(
        "gelatin-160", n_trials=1, seed=3,
        protocol=InsertionProtocol(final_depth_m=0.01, rest_before_s=0.1, rest_after_s=0.1),
    )
    path = tmp_path_factory.mktemp("fuzz") / "orig.h5"
    write_log(log, path)
    chunks: list[range] = []
    with h5py.File(path, "r") as f:
        def visit(name: str, obj: object) -> None:
            if isinstance(obj, h5py.Dataset) and obj.chunks is not None:
                for i in range(obj.id.get_num_chunks()):
                    info = obj.id.get_chunk_info(i)
                    chunks.append(range(info.byte_offset, info.byte_offset + info.size))
        f.visititems(visit)
    assert chunks
    return path, read_log(path), chunks


def _arrays(log: ExperimentLog) -> dict[str, bytes]:
    """Everything the log says, as bytes: arrays (bit for bit) and metadata."""
    n = log.needle
    out: dict[str, bytes] = {
        "meta": repr((log.format_version, n.length_m, n.clamp_offset_m, n.flexural_rigidity_nm2,
                      log.needle_geometry, list(log.trials))).encode(),
    }
    for name, tr in log.trials.items():
        out[f"{name}/meta"] = repr((tr.tissue, tr.description, tr.reference and tr.reference.source)
                                   ).encode()
        parts = {"ft/time_s": tr.ft.time_s, "ft/depth_m": tr.ft.depth_m, "ft/wrench": tr.ft.wrench}
        if tr.us is not None:
            parts.update({"us/time_s": tr.us.time_s, "us/z_m": tr.us.z_m,
                          "us/deflection_m": tr.us.deflection_m})
            if tr.us.sigma_m is not None:
                parts["us/sigma_m"] = tr.us.sigma_m
            if tr.us.available_time_s is not None:
                parts["us/available_time_s"] = tr.us.available_time_s
        ref = tr.reference
        if ref is not None and ref.tip is not None:
            parts.update({"tip/time_s": ref.tip.time_s, "tip/deflection_m": ref.tip.deflection_m})
        if ref is not None and ref.shape is not None:
            parts.update({"shape/time_s": ref.shape.time_s, "shape/z_m": ref.shape.z_m,
                          "shape/deflection_m": ref.shape.deflection_m})
        for key, arr in parts.items():
            out[f"{name}/{key}"] = np.asarray(arr).tobytes() + repr(np.shape(arr)).encode()
    return out


def _read(path: Path) -> tuple[ExperimentLog | None, float]:
    """read_log under the time limits: (log or None if rejected, seconds)."""
    faulthandler.dump_traceback_later(HARD_LIMIT_S, exit=True)
    start = time.monotonic()
    try:
        try:
            log = read_log(path)
        except LogFormatError as err:
            msg = str(err)
            assert "\n" not in msg and msg.startswith(str(path)), msg
            log = None
    finally:
        faulthandler.cancel_dump_traceback_later()
    elapsed = time.monotonic() - start
    assert elapsed < PER_MUTANT_S, f"{path.name}: read took {elapsed:.1f} s"
    return log, elapsed


# ---------------------------------------------------------------------------
# byte mutants
# ---------------------------------------------------------------------------


def _byte_mutants(size: int, rng: np.random.Generator) -> list[tuple[str, int, int, int]]:
    """(kind, start, stop, xor-or-0); half of the offsets in the first 8 KiB,
    where most of the metadata (superblock, root, heap) is."""
    out: list[tuple[str, int, int, int]] = []

    def offset() -> int:
        return int(rng.integers(0, min(size, 8192)) if rng.random() < 0.5 else rng.integers(0, size))

    for _ in range(N_FLIPS):
        start = offset()
        n = int(rng.choice([1, 1, 1, 2, 4, 8]))
        out.append(("flip", start, min(start + n, size), int(rng.integers(1, 256))))
    for _ in range(N_ZEROS):
        start = offset()
        n = int(rng.choice([8, 64, 256, 1024, 2048]))
        out.append(("zero", start, min(start + n, size), 0))
    for _ in range(N_TRUNCATIONS):
        out.append(("truncate", int(rng.integers(0, size)), size, 0))
    return out


def _apply(data: bytes, kind: str, start: int, stop: int, xor: int) -> bytes:
    buf = bytearray(data)
    if kind == "truncate":
        return bytes(buf[:start])
    if kind == "zero":
        buf[start:stop] = bytes(stop - start)
    else:
        for i in range(start, stop):
            buf[i] ^= xor
    return bytes(buf)


def _changed_chunk_bytes(before: bytes, after: bytes, start: int, stop: int,
                         chunks: list[range]) -> bool:
    for i in range(start, min(stop, len(after))):
        if before[i] != after[i] and any(i in r for r in chunks):
            return True
    return False


def test_byte_mutants_end_in_ok_or_log_format_error(original, tmp_path: Path) -> None:
    path, log, chunks = original
    data = path.read_bytes()
    reference = _arrays(log)
    rng = np.random.default_rng(SEED)
    mutants = _byte_mutants(len(data), rng)
    outcomes: Counter[str] = Counter()
    slowest = 0.0
    for k, (kind, start, stop, xor) in enumerate(mutants):
        mutated = _apply(data, kind, start, stop, xor)
        target = tmp_path / f"m{k:03d}-{kind}-{start}.h5"
        target.write_bytes(mutated)
        got, elapsed = _read(target)
        slowest = max(slowest, elapsed)
        if got is None:
            outcomes[f"{kind}: rejected"] += 1
        elif (now := _arrays(got)) == reference:
            outcomes[f"{kind}: accepted, data equal"] += 1
        else:
            touched = kind != "truncate" and _changed_chunk_bytes(data, mutated, start, stop, chunks)
            arrays_equal = all(now.get(key) == v for key, v in reference.items()
                               if not key.endswith("meta"))
            assert arrays_equal or not touched, (
                f"{target.name}: {kind} of bytes [{start}, {stop}) changed checksummed chunk "
                f"bytes, and the changed data was accepted silently"
            )
            outcomes[f"{kind}: accepted, unchecksummed metadata changed"] += 1
        target.unlink()
    assert sum(outcomes.values()) == len(mutants) == N_FLIPS + N_ZEROS + N_TRUNCATIONS
    # truncations are always refused (the file's end-of-file address says so)
    assert outcomes["truncate: rejected"] == N_TRUNCATIONS, outcomes
    # and the suite is not vacuous: many mutants are rejected
    assert sum(v for k, v in outcomes.items() if k.endswith("rejected")) > len(mutants) // 4
    print(dict(sorted(outcomes.items())), f"slowest {slowest:.2f} s")


# ---------------------------------------------------------------------------
# structural mutants (h5py)
# ---------------------------------------------------------------------------

Mutation = Callable[[h5py.File, np.random.Generator], None]


def _objects(f: h5py.File, kind: type) -> list[str]:
    names: list[str] = []
    f.visititems(lambda n, o: names.append(n) if isinstance(o, kind) else None)
    return sorted(names)


def _pick(names: list[str], rng: np.random.Generator) -> str:
    return names[int(rng.integers(0, len(names)))]


def _delete(f, rng):
    del f[_pick(_objects(f, h5py.HLObject), rng)]


def _rename(f, rng):
    name = _pick(_objects(f, h5py.HLObject), rng)
    parent = name.rsplit("/", 1)[0] if "/" in name else ""
    f.move(name, f"{parent}/renamed_{int(rng.integers(0, 99))}" if parent else "renamed")


def _replace_dataset(f, rng, make):
    name = _pick(_objects(f, h5py.Dataset), rng)
    old = f[name]
    data, attrs = old[()], dict(old.attrs)
    del f[name]
    new = make(f, name, data, rng)
    if isinstance(new, h5py.Dataset):
        for k, v in attrs.items():
            new.attrs[k] = v


def _wrong_dtype(f, rng):
    def make(f, name, data, rng):
        choice = int(rng.integers(0, 6))
        if choice == 0:
            return f.create_dataset(name, data=np.array([b"x"] * max(1, len(data))))
        if choice == 1:
            return f.create_dataset(name, data=np.asarray(data).astype(np.complex128))
        if choice == 2:
            return f.create_dataset(name, data=np.asarray(data) > 0)
        if choice == 3:
            rec = np.zeros(np.shape(data)[:1], dtype=[("a", "f8"), ("b", "i4")])
            return f.create_dataset(name, data=rec)
        if choice == 4:
            return f.create_dataset(name, data=np.asarray(data).astype(np.float16))
        return f.create_dataset(name, data=np.asarray(data).astype(np.uint8))
    _replace_dataset(f, rng, make)


def _wrong_shape(f, rng):
    def make(f, name, data, rng):
        arr = np.asarray(data)
        choice = int(rng.integers(0, 6))
        if choice == 0:
            return f.create_dataset(name, data=arr.T.copy())
        if choice == 1:
            return f.create_dataset(name, data=arr[:-1])
        if choice == 2:
            return f.create_dataset(name, data=np.concatenate([arr, arr[-1:]]))
        if choice == 3:
            return f.create_dataset(name, data=arr.reshape(-1)[:1].reshape(()))
        if choice == 4:
            return f.create_dataset(name, data=h5py.Empty("f8"))
        return f.create_dataset(name, data=arr[..., None])
    _replace_dataset(f, rng, make)


def _group_for_dataset(f, rng):
    _replace_dataset(f, rng, lambda f, name, data, rng: f.create_group(name))


def _dataset_for_group(f, rng):
    name = _pick(_objects(f, h5py.Group), rng)
    del f[name]
    f.create_dataset(name, data=np.zeros(3))


_BAD_VALUES = [
    lambda rng: int(rng.integers(-5, 5)), lambda rng: "text", lambda rng: np.nan,
    lambda rng: np.inf, lambda rng: np.zeros(3), lambda rng: np.array([b"a", b"b"]),
    lambda rng: b"\xff\xfe", lambda rng: True, lambda rng: -1e300, lambda rng: 1e-300,
    lambda rng: np.array([1.0 + 2j]), lambda rng: "",
]


def _wrong_attribute(f, rng):
    holders = ["/", "/needle", *[f"/{n}" for n in _objects(f, h5py.HLObject)]]
    obj = f[_pick(holders, rng)]
    names = list(obj.attrs) or ["unit"]
    name = _pick(names, rng)
    value = _BAD_VALUES[int(rng.integers(0, len(_BAD_VALUES)))](rng)
    del_first = name in obj.attrs
    if del_first:
        del obj.attrs[name]
    obj.attrs[name] = value


def _delete_attribute(f, rng):
    holders = [h for h in ["/", "/needle", *[f"/{n}" for n in _objects(f, h5py.HLObject)]]
               if len(f[h].attrs)]
    obj = f[_pick(holders, rng)]
    del obj.attrs[_pick(list(obj.attrs), rng)]


def _links(f, rng):
    name = _pick(_objects(f, h5py.HLObject), rng)
    del f[name]
    choice = int(rng.integers(0, 3))
    if choice == 0:
        f[name] = h5py.SoftLink("/" + name)                    # a cycle
    elif choice == 1:
        f[name] = h5py.ExternalLink("no-such-file.h5", "/x")   # dangling external
    else:
        f[name] = h5py.SoftLink("/needle")                     # the wrong object


def _huge(f, rng):
    name = _pick([n for n in _objects(f, h5py.Dataset)], rng)
    old_shape = f[name].shape
    del f[name]
    rows = int(rng.choice([10**7, 10**9, 2**40]))
    shape = (rows,) + tuple(old_shape[1:])
    f.create_dataset(name, shape=shape, dtype="f8", chunks=(1024,) + tuple(old_shape[1:]))


STRUCTURAL: list[tuple[str, Mutation, int]] = [
    ("delete", _delete, 20),
    ("rename", _rename, 10),
    ("wrong-dtype", _wrong_dtype, 20),
    ("wrong-shape", _wrong_shape, 20),
    ("group-for-dataset", _group_for_dataset, 6),
    ("dataset-for-group", _dataset_for_group, 6),
    ("wrong-attribute", _wrong_attribute, 30),
    ("delete-attribute", _delete_attribute, 10),
    ("links", _links, 12),
    ("huge", _huge, 6),
]


def test_structural_mutants_end_in_ok_or_log_format_error(original, tmp_path: Path) -> None:
    path, _, _ = original
    rng = np.random.default_rng(SEED + 1)
    outcomes: Counter[str] = Counter()
    k = 0
    for kind, mutate, count in STRUCTURAL:
        for _ in range(count):
            target = tmp_path / f"s{k:03d}-{kind}.h5"
            k += 1
            shutil.copyfile(path, target)
            with h5py.File(target, "r+") as f:
                mutate(f, rng)
            got, _ = _read(target)
            outcomes[f"{kind}: {'accepted' if got is not None else 'rejected'}"] += 1
            target.unlink()
    assert sum(outcomes.values()) == sum(c for _, _, c in STRUCTURAL)
    # deleting required things, huge declarations and wrong dtypes are mostly refused
    assert outcomes["huge: rejected"] == 6, outcomes
    assert outcomes["wrong-dtype: rejected"] >= 10, outcomes
    print(dict(sorted(outcomes.items())))

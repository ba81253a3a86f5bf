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

Issue 20 adds, seeded as well: data from outside the file (external links,
virtual datasets, external raw storage: always refused, naming the object),
dtypes (read as their float64 cast, exactly, or refused), semantics
(detections mutated in unit, clock and bounds: accepted exactly when
``add_us``'s rules, re-implemented here from the docs, accept them; unit
attributes: a spelling of SI is read, another unit refused), and mappings
(TOML nested up to 20000 deep: one line; CSV cells: read exactly when the
documented grammar says so, and then as ``float()`` reads them).

Decision rule in short: the mutated byte range is intersected with the byte
ranges of all chunks (from ``get_chunk_info``) *before* the mutation; a
non-empty intersection where the bytes really changed means "checksummed data
touched", and then acceptance requires bit-for-bit equal arrays.
"""

from __future__ import annotations

import faulthandler
import re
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


# ---------------------------------------------------------------------------
# issue 20: data from outside the file, dtypes
# ---------------------------------------------------------------------------


def _datasets(f: h5py.File) -> list[str]:
    return [n for n in _objects(f, h5py.Dataset) if f[n].size]


def _outside_external_link(f, rng, folder):
    name = _pick(_datasets(f), rng)
    data = f[name][()]
    del f[name]
    target = folder / f"src{int(rng.integers(0, 10**6))}.h5"
    if rng.random() < 0.5:  # a live target with the very same values: still refused
        with h5py.File(target, "w") as o:
            o["d"] = data
    f[name] = h5py.ExternalLink(str(target), "/d")
    return name


def _outside_virtual(f, rng, folder):
    name = _pick(_datasets(f), rng)
    data = f[name][()]
    del f[name]
    target = folder / f"vsrc{int(rng.integers(0, 10**6))}.h5"
    if rng.random() < 0.5:
        with h5py.File(target, "w") as o:
            o["d"] = data
    layout = h5py.VirtualLayout(shape=data.shape, dtype=data.dtype)
    layout[...] = h5py.VirtualSource(str(target), "/d", shape=data.shape)
    f.create_virtual_dataset(name, layout, fillvalue=0)
    return name


def _outside_external_storage(f, rng, folder):
    name = _pick(_datasets(f), rng)
    data = np.ascontiguousarray(f[name][()], dtype="<f8")
    del f[name]
    raw = folder / f"raw{int(rng.integers(0, 10**6))}.bin"
    # the right bytes, or a 16-byte file (read as zeros before issue 20)
    raw.write_bytes(data.tobytes() if rng.random() < 0.5 else bytes(16))
    f.create_dataset(name, shape=data.shape, dtype="<f8", external=[(str(raw), 0, h5py.h5f.UNLIMITED)])
    return name


def _outside_extra_link(f, rng, folder):
    groups = _objects(f, h5py.Group)
    name = _pick(groups, rng) + f"/extra{int(rng.integers(0, 99))}"
    f[name] = h5py.ExternalLink("elsewhere.h5", "/x")
    return name


OUTSIDE = [
    ("external-link", _outside_external_link, 10),
    ("virtual", _outside_virtual, 10),
    ("external-storage", _outside_external_storage, 10),
    ("extra-external-link", _outside_extra_link, 5),
]

_DTYPES = ["<f4", ">f8", ">f4", "<i8", "<i2", ">i4", "<u8", "<u2", "|u1", "<f2"]


def test_data_from_outside_the_file_is_always_refused(original, tmp_path: Path) -> None:
    path, _, _ = original
    rng = np.random.default_rng(SEED + 2)
    k = 0
    for kind, mutate, count in OUTSIDE:
        for _ in range(count):
            target = tmp_path / f"o{k:03d}-{kind}.h5"
            k += 1
            shutil.copyfile(path, target)
            with h5py.File(target, "r+") as f:
                name = mutate(f, rng, tmp_path)
            faulthandler.dump_traceback_later(HARD_LIMIT_S, exit=True)
            try:
                with pytest.raises(LogFormatError) as info:
                    read_log(target)
            finally:
                faulthandler.cancel_dump_traceback_later()
            msg = str(info.value)
            assert "\n" not in msg and msg.startswith(f"{target}: /{name}: "), msg
            assert "self-contained" in msg, msg


def test_dtype_mutants_read_as_the_cast_values_or_are_refused(original, tmp_path: Path) -> None:
    """Any numeric dtype is read as its float64 value (``item[()]`` cast), exactly."""
    path, _, _ = original
    rng = np.random.default_rng(SEED + 3)
    outcomes: Counter[str] = Counter()
    with h5py.File(path, "r") as f:
        names = _datasets(f)
    for k in range(30):
        name = _pick(names, rng)
        dtype = _DTYPES[int(rng.integers(0, len(_DTYPES)))]
        target = tmp_path / f"d{k:03d}.h5"
        shutil.copyfile(path, target)
        with h5py.File(target, "r+") as f:
            old = f[name]
            attrs = dict(old.attrs)
            with np.errstate(all="ignore"):
                stored = np.asarray(old[()]).astype(dtype)
            del f[name]
            new = f.create_dataset(name, data=stored)
            for a, v in attrs.items():
                new.attrs[a] = v
        got, _ = _read(target)
        if got is None:
            outcomes["rejected"] += 1
            continue
        outcomes["accepted"] += 1
        parts = name.split("/")  # trials/<t>/<stream>/<dataset> or trials/<t>/reference/<x>/<dataset>
        trial = got.trials[parts[1]]
        obj = {"ft": trial.ft, "us": trial.us}.get(parts[2])
        if parts[2] == "reference":
            obj = getattr(trial.reference, parts[3])
        value = getattr(obj, "wrench" if parts[-1] == "wrench" else parts[-1])
        assert np.array_equal(value, stored.astype(np.float64), equal_nan=True), name
    assert sum(outcomes.values()) == 30
    print(dict(outcomes))


# ---------------------------------------------------------------------------
# issue 20: semantics (units, clocks, bounds)
# ---------------------------------------------------------------------------

L_FUZZ = 0.19  # simulate_log's needle


def _admissible(log_path: Path, t_ft: np.ndarray, us: dict[str, np.ndarray]) -> bool:
    """add_us's rules, written here from docs/log-format.md (Detections), one detection at a time."""
    from needlefuse.model import DEPTH_TOLERANCE_M, US_SIGMA_MAX_M, US_TIME_MARGIN_S

    lo, hi = t_ft[0] - US_TIME_MARGIN_S, t_ft[-1] + US_TIME_MARGIN_S
    for i in range(us["time_s"].size):
        if not 0.0 <= us["z_m"][i] <= L_FUZZ + DEPTH_TOLERANCE_M:
            return False
        if not lo <= us["time_s"][i] <= hi or not lo <= us["available_time_s"][i] <= hi:
            return False
        if not 0.0 < us["sigma_m"][i] <= US_SIGMA_MAX_M:
            return False
    return True


_US_MUTATIONS = {
    "z_m": [lambda z: z * 1e3, lambda z: -z, lambda z: z + 0.3, lambda z: np.minimum(z + 1e-13, 0.19)],
    "time_s": [lambda t: t * 1e3, lambda t: t + 1.7e9, lambda t: t + 0.5],
    "available_time_s": [lambda t: t * 1e3, lambda t: t + 1.7e9, lambda t: t + 0.5],
    "sigma_m": [lambda s: s * 1e3, lambda s: s * 1e200, lambda s: s * 10.0, lambda s: s],
}


def test_semantic_mutants_follow_add_us_rules(original, tmp_path: Path) -> None:
    path, log, _ = original
    trial_name = next(iter(log.trials))
    tr = log.trials[trial_name]
    base_us = {k: np.array(getattr(tr.us, k)) for k in ("time_s", "z_m", "sigma_m", "available_time_s")}
    rng = np.random.default_rng(SEED + 4)
    outcomes: Counter[str] = Counter()
    for k in range(40):
        us = {key: v.copy() for key, v in base_us.items()}
        field = _pick(list(_US_MUTATIONS), rng)
        fn = _US_MUTATIONS[field][int(rng.integers(0, len(_US_MUTATIONS[field])))]
        sel = rng.random(us[field].size) < 0.3
        with np.errstate(over="ignore"):
            us[field][sel] = fn(us[field])[sel]
        if field == "time_s":  # keep the stream's own rules: increasing, available after acquired
            us["time_s"] = np.sort(us["time_s"])
            us["available_time_s"] = np.maximum(us["available_time_s"], us["time_s"])
        if np.any(np.diff(us["time_s"]) <= 0) or np.any(us["available_time_s"] < us["time_s"]):
            continue
        target = tmp_path / f"u{k:03d}.h5"
        shutil.copyfile(path, target)
        with h5py.File(target, "r+") as f:
            for key, v in us.items():
                ds = f[f"trials/{trial_name}/us/{key}"]
                del f[f"trials/{trial_name}/us/{key}"]
                f[f"trials/{trial_name}/us/{key}"] = v
                del ds
        got, _ = _read(target)
        expected = _admissible(target, np.asarray(tr.ft.time_s), us)
        assert (got is not None) == expected, (field, k)
        outcomes[f"{field}: {'accepted' if expected else 'rejected'}"] += 1
    assert sum(v for key, v in outcomes.items() if key.endswith("rejected")) >= 10, outcomes
    print(dict(sorted(outcomes.items())))


def test_unit_attribute_mutants(original, tmp_path: Path) -> None:
    """A wrong unit attribute is refused (the reader never converts), a spelling of SI is read."""
    path, _, _ = original
    rng = np.random.default_rng(SEED + 5)
    spellings = {
        "s": (["s", "sec", "seconds", "SI"], ["ms", "us", "min", "h"]),
        "m": (["m", "metre", "meters"], ["mm", "cm", "in", "µm"]),
    }
    with h5py.File(path, "r") as f:
        names = [n for n in _datasets(f) if n.endswith(("time_s", "depth_m", "z_m", "deflection_m"))]
    for k in range(30):
        name = _pick(names, rng)
        unit = "s" if name.endswith("_s") else "m"
        good = rng.random() < 0.5
        choices = spellings[unit][0 if good else 1]
        text = choices[int(rng.integers(0, len(choices)))]
        target = tmp_path / f"a{k:03d}.h5"
        shutil.copyfile(path, target)
        with h5py.File(target, "r+") as f:
            f[name].attrs["unit"] = text
        got, _ = _read(target)
        assert (got is not None) == good, (name, text)


# ---------------------------------------------------------------------------
# issue 20: mappings (TOML nesting, CSV grammar)
# ---------------------------------------------------------------------------

_MAPPING_HEAD = """format = "needlefuse-import"
version = 1
[needle]
length_m = 0.19
clamp_offset_m = 0.05
flexural_rigidity_nm2 = 0.0207
[[trial]]
name = "t1"
tissue = "gelatin"
  [trial.ft]
  source = "ft.csv"
  time = "t"
  depth = "b"
  wrench = ["fx", "fy", "fz", "mx", "my", "mz"]
"""

#: The documented cell grammar (docs/import.md), written independently of the reader.
_NUM = r'[ \t]*([+-]?([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][+-]?[0-9]+)?|[+-]?(nan|inf|infinity))?[ \t]*'
_GRAMMAR = re.compile(f'{_NUM}|"{_NUM}"', re.IGNORECASE | re.ASCII)


def test_toml_nesting_mutants_are_one_line(tmp_path: Path) -> None:
    from needlefuse.data import ImportMappingError, import_mapping

    rng = np.random.default_rng(SEED + 6)
    for k in range(12):
        depth = int(rng.choice([50, 500, 1500, 5000, 20000]))
        opener, closer = (("[", "]") if rng.random() < 0.5 else ("{a=", "}"))
        nest = opener * depth + ("1" if opener != "[" else "") + closer * depth
        where = int(rng.integers(0, 3))
        text = [_MAPPING_HEAD.replace("version = 1", f"version = {nest}"),
                _MAPPING_HEAD + f"  extra = {nest}\n",
                f"x = {nest}\n" + _MAPPING_HEAD][where]
        mapping = tmp_path / f"n{k:02d}.toml"
        mapping.write_text(text)
        with pytest.raises(ImportMappingError) as info:
            import_mapping(mapping)
        msg = str(info.value)
        assert "\n" not in msg and msg.startswith(str(mapping)) and len(msg) < 400, msg


def test_csv_grammar_mutants(tmp_path: Path) -> None:
    """A cell in a named column is read iff the grammar says so, and then as float() reads it."""
    from needlefuse.data import ImportMappingError, import_mapping

    rng = np.random.default_rng(SEED + 7)
    tokens = ["1", "0", "9", ".", "e", "E", "+", "-", "_", " ", "nan", "inf", "١", "٠", "１", "\u00a0",
              "x", "d", "0x", "Infinity", "NaN", '"']
    (tmp_path / "m.toml").write_text(_MAPPING_HEAD)
    outcomes: Counter[str] = Counter()
    for _ in range(80):
        if rng.random() < 0.5:  # a number as a writer may print it, perhaps padded or quoted
            value = float(rng.normal() * 10.0 ** int(rng.integers(-6, 6)))
            forms = [repr(value), f"{value:.3e}", f"{value:.4f}", f"{value:g}".upper()]
            text = forms[int(rng.integers(0, 4))]
            pad = [" ", "", "\t"][int(rng.integers(0, 3))]
            cell = f'{pad}"{text}"{pad}' if rng.random() < 0.2 else f"{pad}{text}{pad}"
        else:
            cell = "".join(rng.choice(tokens, size=int(rng.integers(1, 5))))
        if cell.count('"') not in (0, 2) or (cell.count('"') == 2 and not (cell.strip(" ").startswith('"')
                                                                          and cell.strip(" ").endswith('"'))):
            cell = cell.replace('"', "")
        rows = ["t,b,fx,fy,fz,mx,my,mz"] + [f"{0.01 * i!r},0.01,0,0.1,0,-0.02,0,0" for i in range(5)]
        parts = rows[3].split(",")
        col = int(rng.integers(2, 8))
        parts[col] = cell
        rows[3] = ",".join(parts)
        (tmp_path / "ft.csv").write_text("\n".join(rows) + "\n", encoding="utf-8")
        ok = _GRAMMAR.fullmatch(cell) is not None
        try:
            log = import_mapping(tmp_path / "m.toml")
        except ImportMappingError as err:
            assert not ok or "non-finite" in str(err) or "partly" in str(err), (cell, str(err))
            assert "\n" not in str(err)
            outcomes["rejected"] += 1
            continue
        assert ok, repr(cell)
        body = cell.strip('"').strip(" \t")
        expected = float(body) if body else float("nan")
        got = log.trials["t1"].ft.wrench[2, col - 2]
        assert got == expected or (np.isnan(got) and np.isnan(expected)), (cell, got)
        outcomes["accepted"] += 1
    assert outcomes["rejected"] >= 20 and outcomes["accepted"] >= 20, outcomes
    print(dict(outcomes))

"""Checkpoints: the world model and its estimators' own state, on disk, crash-safe.

A restarted executive resumes from the newest *good* checkpoint, so a crash loses at most one
checkpoint interval and never the hot-motor history or the map (issue 4, DESIGN "persistent").

Files: ``ckpt-00000042.kzk`` in one directory, numbered; the newest ``keep`` are kept. Each is::

    KEIZOKU-CHECKPOINT 1\\n
    {"seq": 42, "stamp": 31.5, "payload_bytes": 123456, "sha256": "...", "codec": "pickle-5", ...}\\n
    <payload_bytes of payload>

Writing is atomic: write a temporary file in the same directory, fsync it, ``os.replace`` it
onto its final name, fsync the directory. A crash mid-write leaves a stray temporary file (ignored)
and the previous checkpoints intact; a file cut short or damaged later is caught by the length
and the SHA-256 of the payload, reported in one line, and the previous good one is used.

Payload: ``pickle`` protocol 5 of ``{"entries": {key: (value, stamp, version)}, "estimators":
{name: state_dict}, "stamp": ...}``. Why pickle and not ``.npz`` + JSON: entry values are frozen
dataclasses of numpy arrays written by several estimators (some not written yet); pickle
round-trips them exactly (dtypes, read-only-ness restored by the store, shared arrays stored once:
the map builder's state *is* the ``map`` entry's object, so the cloud is written once), and
protocol 5 writes array buffers raw, so a 1M-voxel map costs its bytes, not a text encoding. A
JSON + npz converter would need a schema per type and break whenever a type gains a field. The
cost of pickle - loading can run code - is bounded three ways: the checksum (integrity), a
restricted unpickler that resolves only numpy, ``keizoku`` and a few harmless builtins, and the
directory being the robot's own. The header carries a format version; a payload that does not
unpickle (an incompatible version) is reported and skipped like a corrupt one.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import pickle
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from keizoku.world_model.estimator import Estimator
from keizoku.world_model.store import Entry, WorldModel

log = logging.getLogger(__name__)

MAGIC = b"KEIZOKU-CHECKPOINT 1\n"
CODEC = "pickle-5"
DEFAULT_KEEP = 3
_NAME = re.compile(r"^ckpt-(\d{8})\.kzk$")
_MAX_HEADER = 1 << 16


class CheckpointError(ValueError):  # a bad --resume argument: the CLI reports it in one line
    """No usable checkpoint (or one cannot be written); ``str()`` is one line."""


@dataclass(frozen=True)
class LoadedCheckpoint:
    """A verified checkpoint read back.

    Attributes:
        path: the file it came from.
        seq: its number.
        stamp: world-model time it was taken at [s].
        entries: world entries to restore (``WorldModel.restore``).
        estimator_states: estimator name -> ``state_dict``.
        report: one line if newer checkpoints had to be skipped (None if the newest was good).
        skipped: one line per skipped file.
        header: the file's header.
    """

    path: Path
    seq: int
    stamp: float
    entries: Mapping[str, Entry]
    estimator_states: Mapping[str, dict]
    report: str | None = None
    skipped: tuple[str, ...] = ()
    header: Mapping[str, Any] = field(default_factory=dict)

    @property
    def estimators(self) -> Mapping[str, dict]:
        """Alias of ``estimator_states`` (the name the runner's resume path reads)."""
        return self.estimator_states


# ------------------------------------------------------------------------------------------------
# Restricted unpickling
# ------------------------------------------------------------------------------------------------

_SAFE_BUILTINS = frozenset({"complex", "frozenset", "set", "slice", "range", "bytearray", "bytes",
                            "float", "int", "bool", "str", "tuple", "list", "dict"})


class _Unpickler(pickle.Unpickler):
    """Resolves only numpy, keizoku and harmless builtins (checkpoints hold nothing else)."""

    def find_class(self, module: str, name: str) -> Any:
        top = module.split(".")[0]
        if top in ("numpy", "keizoku") or (module == "builtins" and name in _SAFE_BUILTINS) \
                or (module == "collections" and name in ("OrderedDict", "defaultdict")):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"checkpoint names {module}.{name}, which is not allowed")


def _loads(payload: bytes) -> Any:
    return _Unpickler(io.BytesIO(payload)).load()


# ------------------------------------------------------------------------------------------------
# Files
# ------------------------------------------------------------------------------------------------


def _checkpoints(directory: Path) -> list[tuple[int, Path]]:
    """(seq, path) of every checkpoint file, newest first."""
    if not directory.is_dir():
        return []
    out = []
    for p in directory.iterdir():
        m = _NAME.match(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out, reverse=True)


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # not supported (Windows): the rename is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _payload(world: WorldModel, estimators: Sequence[Estimator]) -> tuple[bytes, list[str], list[str]]:
    """Pickled payload, the entry keys in it, and the keys that could not be pickled."""
    names = [e.name for e in estimators]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise CheckpointError(f"estimator names must be unique for checkpointing; repeated: {', '.join(sorted(dup))}")
    snap = world.snapshot()
    entries = {k: (e.value, e.stamp, e.version) for k, e in snap.items()}
    states = {e.name: e.state_dict() for e in estimators}
    doc = {"entries": entries, "estimators": states, "stamp": float(snap.stamp)}
    try:
        return pickle.dumps(doc, protocol=5), sorted(entries), []
    except Exception:
        pass
    # Some value does not pickle: keep every entry that does (one bad writer must not cost the
    # thermal history), and say which were left out.
    bad = []
    for k, v in list(entries.items()):
        try:
            pickle.dumps(v, protocol=5)
        except Exception:
            bad.append(k)
            del entries[k]
    try:
        return pickle.dumps(doc, protocol=5), sorted(entries), bad
    except Exception as exc:
        raise CheckpointError(f"estimator state does not pickle: {_first_line(exc)}") from None


def _first_line(exc: BaseException) -> str:
    s = str(exc).strip()
    return s.splitlines()[0] if s else type(exc).__name__


def save_checkpoint(directory: str | os.PathLike[str], world: WorldModel, estimators: Iterable[Estimator] = (),
                    keep: int = DEFAULT_KEEP) -> Path:
    """Write a new numbered checkpoint atomically and prune to the newest ``keep``.

    Args:
        directory: checkpoint directory (created if missing).
        world: the world model (its snapshot is written).
        estimators: estimators whose ``state_dict`` goes with it (names must be unique).
        keep: how many checkpoints to keep (>= 2 so a damaged newest one has a fallback).

    Returns:
        The path written.

    Raises:
        CheckpointError: the directory cannot be written or the state does not pickle.
    """
    d = Path(directory)
    keep = max(int(keep), 1)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CheckpointError(f"cannot create checkpoint directory {d}: {_first_line(exc)}") from None
    payload, keys, bad = _payload(world, list(estimators))
    existing = _checkpoints(d)
    seq = existing[0][0] + 1 if existing else 1
    header = {"format": "keizoku-checkpoint", "version": 1, "seq": seq, "stamp": float(world.stamp),
              "created_unix": time.time(), "payload_bytes": len(payload),
              "sha256": hashlib.sha256(payload).hexdigest(), "codec": CODEC, "entries": keys,
              "estimators": [e.name for e in estimators], "unpicklable_entries": bad}
    final = d / f"ckpt-{seq:08d}.kzk"
    tmp = d / f".ckpt-{seq:08d}.kzk.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            f.write(MAGIC)
            f.write(json.dumps(header, separators=(",", ":")).encode() + b"\n")
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
        _fsync_dir(d)
    except OSError as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise CheckpointError(f"cannot write checkpoint {final}: {_first_line(exc)}") from None
    if bad:
        log.warning("checkpoint %s left out entries that do not pickle: %s", final.name, ", ".join(bad))
    for _, old in _checkpoints(d)[keep:]:
        try:
            old.unlink()
        except OSError:
            pass
    return final


def read_checkpoint(path: str | os.PathLike[str]) -> tuple[dict, Any]:
    """Verify and decode one checkpoint file.

    Returns:
        ``(header, payload_object)``.

    Raises:
        CheckpointError: one line saying what is wrong (truncated, checksum mismatch, ...).
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"unreadable ({_first_line(exc)})") from None
    if not data.startswith(MAGIC):
        raise CheckpointError("not a keizoku checkpoint (bad magic)" if len(data) >= len(MAGIC)
                              else f"truncated ({len(data)} bytes, no header)")
    nl = data.find(b"\n", len(MAGIC), len(MAGIC) + _MAX_HEADER)
    if nl < 0:
        raise CheckpointError(f"truncated ({len(data)} bytes, header incomplete)")
    try:
        header = json.loads(data[len(MAGIC):nl])
        size, digest = int(header["payload_bytes"]), str(header["sha256"])
    except (ValueError, KeyError, TypeError):
        raise CheckpointError("corrupt header") from None
    payload = data[nl + 1:]
    if len(payload) < size:
        raise CheckpointError(f"truncated (payload {len(payload)} of {size} bytes)")
    if len(payload) > size:
        raise CheckpointError(f"corrupt (payload {len(payload)} bytes, header says {size})")
    if hashlib.sha256(payload).hexdigest() != digest:
        raise CheckpointError("corrupt (checksum mismatch)")
    if header.get("codec") != CODEC:
        raise CheckpointError(f"unknown codec {header.get('codec')!r}")
    try:
        obj = _loads(payload)
    except Exception as exc:  # checksum fine but it does not decode: an incompatible version
        raise CheckpointError(f"does not decode ({_first_line(exc)})") from None
    if not isinstance(obj, dict) or "entries" not in obj or "estimators" not in obj:
        raise CheckpointError("does not hold world entries and estimator states")
    return header, obj


def load_latest(directory: str | os.PathLike[str]) -> LoadedCheckpoint:
    """The newest checkpoint that verifies; newer bad ones are skipped and reported.

    The report (``LoadedCheckpoint.report``, also logged as a warning) is one line such as
    ``checkpoint ckpt-00000007.kzk is truncated (payload 100 of 5120 bytes); resumed from
    ckpt-00000006.kzk (t = 12.0 s)``.

    Raises:
        CheckpointError: no checkpoint in ``directory``, or none of them is good (one line).
    """
    d = Path(directory)
    files = _checkpoints(d)
    if not files:
        raise CheckpointError(f"no checkpoint in {d}")
    skipped: list[str] = []
    for seq, path in files:
        try:
            header, obj = read_checkpoint(path)
        except CheckpointError as exc:
            skipped.append(f"{path.name} is {exc}")
            continue
        entries = {k: Entry(v[0], float(v[1]), int(v[2])) for k, v in obj["entries"].items()}
        report = None
        if skipped:
            more = f" (and {len(skipped) - 1} more)" if len(skipped) > 1 else ""
            report = (f"checkpoint {skipped[0]}{more}; resumed from {path.name} "
                      f"(t = {float(obj.get('stamp', header.get('stamp', 0.0))):.1f} s)")
            log.warning("%s", report)
        return LoadedCheckpoint(path=path, seq=seq, stamp=float(obj.get("stamp", 0.0)), entries=entries,
                                estimator_states=dict(obj["estimators"]), report=report,
                                skipped=tuple(skipped), header=header)
    raise CheckpointError(f"no good checkpoint in {d}: {len(files)} found, all bad (newest: {skipped[0]})")


def restore(loaded: LoadedCheckpoint, world: WorldModel, estimators: Iterable[Estimator] = ()) -> list[str]:
    """Put a loaded checkpoint back: world entries, then each estimator's state by name.

    Returns:
        One line per problem (an estimator with no saved state, or whose state does not load; it
        then starts fresh). Also logged as warnings.
    """
    world.restore(loaded.entries, loaded.stamp)
    problems = []
    for est in estimators:
        state = loaded.estimator_states.get(est.name)
        if state is None:
            problems.append(f"checkpoint {loaded.path.name} has no state for estimator {est.name!r}")
            continue
        try:
            est.load_state_dict(state)
        except Exception as exc:
            problems.append(f"estimator {est.name!r} did not take its checkpointed state: {_first_line(exc)}")
    for p in problems:
        log.warning("%s", p)
    return problems


def resume(directory: str | os.PathLike[str], world: WorldModel,
           estimators: Iterable[Estimator] = ()) -> LoadedCheckpoint:
    """:func:`load_latest` then :func:`restore` (what ``keizoku run --resume DIR`` does)."""
    loaded = load_latest(directory)
    restore(loaded, world, list(estimators))
    return loaded


class Checkpointer:
    """Checkpoint every ``period`` seconds of world time (and on demand, e.g. at a clean exit).

    Args:
        directory: checkpoint directory.
        period: world-time seconds between checkpoints.
        keep: checkpoints kept.
    """

    def __init__(self, directory: str | os.PathLike[str], period: float = 5.0, keep: int = DEFAULT_KEEP):
        self.directory = Path(directory)
        self.period = float(period)
        self.keep = int(keep)
        self._last: float | None = None
        self.last_path: Path | None = None

    def maybe_save(self, world: WorldModel, estimators: Iterable[Estimator], now: float) -> Path | None:
        """Save if ``period`` has passed since the last save (the first call saves)."""
        if self._last is not None and now - self._last < self.period and now >= self._last:
            return None
        return self.save(world, estimators, now)

    def save(self, world: WorldModel, estimators: Iterable[Estimator], now: float | None = None) -> Path:
        self.last_path = save_checkpoint(self.directory, world, list(estimators), self.keep)
        self._last = float(world.stamp if now is None else now)
        return self.last_path

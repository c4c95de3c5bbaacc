"""Signed command envelopes with replay protection: the robot obeys only the deployment's key.

An operator command travels as ``msgpack([version, operator, seq, t_ms, text]) + tag`` where
``tag`` is HMAC-SHA256 over the packed header and body with the deployment's shared key,
truncated to 16 bytes (128 bits: forgery-proof for this use, and 16 bytes fewer per command on a
9600 bit/s link than the full tag). The robot's :class:`EnvelopeVerifier` refuses, each with a
one-line reason and without touching the executive:

* an envelope longer than :data:`MAX_ENVELOPE` bytes (oversized),
* one that does not unpack to the layout (malformed), or of another version,
* a wrong tag (forged, or signed with another key),
* a sequence number not above the last one accepted from that operator (replayed or reordered),
* a timestamp more than :data:`MAX_AGE_S` from the robot's clock (a recording replayed later, even
  across a robot restart that forgot the sequence numbers).

Why a signed envelope rather than Zenoh's TLS/user-password authentication: it protects the
command itself end to end (whatever bridges or routers sit between the operator station and the
robot, e.g. a ROS 2 bridge), costs 16 bytes, and needs no certificates on the robot; TLS can be
layered under it by the endpoint (``tls/host:port``) where a deployment has certificates.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import time
from dataclasses import dataclass
from pathlib import Path

import msgpack

VERSION = 1
TAG_BYTES = 16
MAX_ENVELOPE = 256  # bytes: a command is short text
MAX_AGE_S = 30.0
MIN_KEY_BYTES = 16
KEY_ENV = "KEIZOKU_LINK_KEY"


class LinkKeyError(ValueError):
    """No usable deployment key; one line."""


class EnvelopeRejected(ValueError):
    """An envelope the robot refuses; ``str()`` is the one-line reason sent back to the operator."""

    def __init__(self, reason: str, seq: int | None = None):
        super().__init__(reason)
        self.reason, self.seq = reason, seq


def load_key(path: str | Path | None = None) -> bytes:
    """The deployment key from a file (``--key-file``) or ``$KEIZOKU_LINK_KEY`` (hex, or raw text)."""
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise LinkKeyError(f"no key file {p}")
        raw = p.read_bytes().strip()
        source = str(p)
    elif os.environ.get(KEY_ENV):
        raw = os.environ[KEY_ENV].strip().encode()
        source = f"${KEY_ENV}"
    else:
        raise LinkKeyError(f"no link key: pass --key-file FILE or set {KEY_ENV} "
                           "(make one with `keizoku operator --make-key FILE`)")
    try:
        key = bytes.fromhex(raw.decode())
    except ValueError:
        key = raw
    if len(key) < MIN_KEY_BYTES:
        raise LinkKeyError(f"the link key from {source} is too short ({len(key)} bytes, at least {MIN_KEY_BYTES})")
    return key


def make_key(path: str | Path) -> Path:
    """Write a fresh random 32-byte key (hex) readable by the owner only."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(os.urandom(32).hex() + "\n")
    return p


def _tag(key: bytes, header_and_body: bytes) -> bytes:
    return hmac.new(key, header_and_body, hashlib.sha256).digest()[:TAG_BYTES]


@dataclass
class EnvelopeSigner:
    """The operator side: numbers and signs each command."""

    key: bytes
    operator: str = "operator"
    seq: int = 0

    def __post_init__(self) -> None:
        self.seq = max(self.seq, int(time.time() * 1000) % (1 << 31))  # restarts keep seq increasing

    def sign(self, text: str, now: float | None = None) -> tuple[int, bytes]:
        self.seq += 1
        t_ms = int((time.time() if now is None else now) * 1000)
        packed = msgpack.packb([VERSION, self.operator, self.seq, t_ms, text], use_bin_type=True)
        return self.seq, packed + _tag(self.key, packed)


@dataclass(frozen=True)
class Verified:
    operator: str
    seq: int
    t: float
    text: str


class EnvelopeVerifier:
    """The robot side: verifies tags, sequence numbers and ages."""

    def __init__(self, key: bytes, max_age_s: float = MAX_AGE_S):
        self.key = key
        self.max_age_s = max_age_s
        self.last_seq: dict[str, int] = {}

    def verify(self, data: bytes, now: float | None = None) -> Verified:
        now = time.time() if now is None else now
        if not isinstance(data, (bytes, bytearray)):
            raise EnvelopeRejected("malformed: not bytes")
        if len(data) > MAX_ENVELOPE:
            raise EnvelopeRejected(f"oversized: {len(data)} bytes (at most {MAX_ENVELOPE})")
        if len(data) <= TAG_BYTES:
            raise EnvelopeRejected("malformed: too short for a signed envelope")
        packed, tag = bytes(data[:-TAG_BYTES]), bytes(data[-TAG_BYTES:])
        try:
            fields = msgpack.unpackb(packed, raw=False, strict_map_key=True)
        except Exception:  # msgpack raises several types for garbage
            raise EnvelopeRejected("malformed: not a msgpack envelope") from None
        if (not isinstance(fields, list) or len(fields) != 5 or not isinstance(fields[1], str)
                or not isinstance(fields[2], int) or not isinstance(fields[3], int) or not isinstance(fields[4], str)):
            raise EnvelopeRejected("malformed: envelope fields are not [version, operator, seq, t_ms, text]")
        version, operator, seq, t_ms, text = fields
        if version != VERSION:
            raise EnvelopeRejected(f"unsupported envelope version {version!r}", seq)
        if not hmac.compare_digest(tag, _tag(self.key, packed)):
            raise EnvelopeRejected("forged: the signature does not match the deployment key", seq)
        last = self.last_seq.get(operator)
        if last is not None and seq <= last:
            raise EnvelopeRejected(f"replayed: sequence {seq} is not after {last}", seq)
        age = now - t_ms / 1000.0
        if abs(age) > self.max_age_s:
            raise EnvelopeRejected(f"stale: signed {age:.0f} s from the robot's clock (at most {self.max_age_s:.0f} s)",
                                   seq)
        self.last_seq[operator] = seq
        return Verified(operator, seq, t_ms / 1000.0, text)

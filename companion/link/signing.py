"""MAVLink 2 signing of the companion's link, as PX4 and ArduPilot sign (docs/WIRE.md §5).

- The key: 32 secret bytes from a file only its owner may read (refused otherwise, saying
  why), or a passphrase turned into a key as MAVProxy's `signing key` does (SHA-256 of it),
  so a ground station given the same passphrase talks to the same vehicle.
- Outgoing: every frame signed (pymavlink's packer), timestamps that never go backwards,
  even across restarts: the last one is kept in an owner-only state file.
- Incoming: with signing required, only frames with a good signature are accepted, except
  the autopilots' own allow-list (RADIO_STATUS, ADSB_VEHICLE, COLLISION). The state file also
  keeps each stream's last accepted timestamp, so a replayed frame is refused after a restart
  too. pymavlink records a stream's timestamp before it checks the signature; a forged frame
  would then block the real stream, so a refused frame's timestamp is taken back.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import stat
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger("companion.link")

KEY_BYTES = 32
# Accepted unsigned even while signatures are required, as PX4 and ArduPilot accept them.
UNSIGNED_ALLOWED_IDS = frozenset({109, 246, 247})  # RADIO_STATUS, ADSB_VEHICLE, COLLISION
SIGNING_EPOCH_S = 1420070400  # 2015-01-01 00:00:00 UTC
STATE_SAVE_PERIOD_S = 10.0


class SigningError(ValueError):
    """A key or state file that cannot be used; the message says which file and why."""


def key_from_passphrase(passphrase: str) -> bytes:
    """MAVProxy's `signing key <passphrase>`: SHA-256 of the passphrase."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def require_owner_only(path: Path, what: str) -> os.stat_result:
    """The file's status; SigningError unless it is a regular file of ours that neither
    group nor others may read or write."""
    try:
        st = path.stat()
    except OSError as exc:
        raise SigningError(f"{what} {path}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise SigningError(f"{what} {path} is not a regular file")
    if st.st_uid != os.getuid():
        raise SigningError(f"{what} {path} belongs to uid {st.st_uid}, not to this user")
    if st.st_mode & 0o077:
        raise SigningError(
            f"{what} {path} is readable or writable by others (mode "
            f"{stat.S_IMODE(st.st_mode):04o}): the key would not be secret. "
            f"Run: chmod 600 {path}")
    return st


def load_key_file(path: str | Path) -> bytes:
    """A 32-byte key: the file holds the 32 bytes, or them as 64 hex digits."""
    p = Path(path).expanduser()
    require_owner_only(p, "signing key file")
    data = p.read_bytes()
    if len(data) == KEY_BYTES:
        return data
    text = data.strip()
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != KEY_BYTES:
        raise SigningError(f"signing key file {p}: expected {KEY_BYTES} bytes (or "
                           f"{2 * KEY_BYTES} hex digits), found {len(data)} bytes")
    return key


def write_key_file(path: str | Path, key: bytes) -> Path:
    """Write a key file readable by its owner only (refuses to overwrite one)."""
    if len(key) != KEY_BYTES:
        raise SigningError(f"a signing key has {KEY_BYTES} bytes, not {len(key)}")
    p = Path(path).expanduser()
    p.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key)
    return p


def timestamp_now() -> int:
    """Signing time: units of 10 us since 2015-01-01 UTC (wall clock)."""
    return int((max(time.time(), SIGNING_EPOCH_S) - SIGNING_EPOCH_S) * 1e5)


def default_state_path() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "ibvs" / "signing-state.json"


@dataclass(frozen=True)
class SigningSettings:
    """What the link signs with: `key` None = signing off (nothing signed or checked)."""

    key: bytes | None = None
    required: bool = True  # refuse unsigned frames (but the allow-list) while keyed
    state_path: Path | None = None  # last timestamps; None: default_state_path()
    link_id: int = 0

    @property
    def enabled(self) -> bool:
        return self.key is not None


@dataclass
class SigningState:
    """Timestamps that must survive a restart: our last outgoing one and, per incoming
    stream (link id, system, component), the last one accepted."""

    timestamp: int = 0
    streams: dict[tuple[int, int, int], int] | None = None

    @staticmethod
    def load(path: Path) -> SigningState:
        if not path.exists():
            return SigningState(0, {})
        require_owner_only(path, "signing state file")
        try:
            data = json.loads(path.read_text())
            streams = {tuple(int(x) for x in k.split("/")): int(v)
                       for k, v in dict(data.get("streams", {})).items()}
            return SigningState(int(data.get("timestamp", 0)), streams)  # type: ignore[arg-type]
        except (ValueError, TypeError, AttributeError) as exc:
            raise SigningError(f"signing state file {path} is unreadable ({exc}); remove it "
                               "only if no replay of old traffic is possible") from None

    def save(self, path: Path) -> None:
        """Atomically, owner-only."""
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        data = {"timestamp": self.timestamp,
                "streams": {"/".join(map(str, k)): v for k, v in (self.streams or {}).items()}}
        tmp = path.with_name(path.name + ".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump(data, f)
        os.replace(tmp, path)


class LinkSigning:
    """Signing applied to the link's packer (outgoing) and its parser (incoming)."""

    def __init__(self, settings: SigningSettings) -> None:
        self.settings = settings
        self.state_path = settings.state_path or default_state_path()
        self.state = SigningState.load(self.state_path) if settings.enabled else SigningState()
        self._parser: Any = None
        self._packer: Any = None
        self._saved_at = 0.0

    @property
    def enabled(self) -> bool:
        return self.settings.enabled

    def sign_with(self, packer: Any) -> None:
        """Sign everything `packer` (a pymavlink MAVLink) packs from now on."""
        if not self.enabled:
            return
        sg = packer.signing
        sg.secret_key = self.settings.key
        sg.link_id = self.settings.link_id & 0xFF
        sg.timestamp = max(timestamp_now(), self.state.timestamp + 1)
        sg.sign_outgoing = True
        self._packer = packer

    def check_with(self, parser: Any) -> None:
        """Check the signatures of what `parser` (a pymavlink MAVLink) decodes."""
        if not self.enabled:
            return
        sg = parser.signing
        sg.secret_key = self.settings.key
        sg.sign_outgoing = False
        sg.timestamp = max(timestamp_now(), self.state.timestamp)
        sg.stream_timestamps.update(self.state.streams or {})
        required = self.settings.required
        sg.allow_unsigned_callback = (
            (lambda _mav, msg_id: msg_id in UNSIGNED_ALLOWED_IDS) if required
            else (lambda _mav, _msg_id: True))
        parser.check_signature = _keep_stream_times_of_refused(parser.check_signature, sg)
        self._parser = parser

    def counts(self) -> dict[str, int]:
        """pymavlink's counters of the parser (good, bad, accepted unsigned)."""
        sg = None if self._parser is None else self._parser.signing
        if sg is None:
            return {}
        return {"good": sg.goodsig_count, "bad": sg.badsig_count,
                "unsigned_accepted": sg.unsigned_count}

    def save(self, now_s: float, force: bool = False) -> None:
        """Keep the timestamps (every STATE_SAVE_PERIOD_S, and when forced at close)."""
        if not self.enabled or (not force and now_s - self._saved_at < STATE_SAVE_PERIOD_S):
            return
        self._saved_at = now_s
        if self._packer is not None:
            self._packer.signing.timestamp = max(self._packer.signing.timestamp,
                                                 timestamp_now())
            self.state.timestamp = self._packer.signing.timestamp
        if self._parser is not None:
            self.state.streams = dict(self._parser.signing.stream_timestamps)
        try:
            self.state.save(self.state_path)
        except OSError as exc:
            log.error("cannot save the signing state to %s: %s", self.state_path, exc)


def _keep_stream_times_of_refused(check: Callable[[Any, int, int], bool], sg: Any
                                  ) -> Callable[[Any, int, int], bool]:
    def checked(msgbuf: Any, src_system: int, src_component: int) -> bool:
        key = (msgbuf[-13], src_system, src_component)
        before = sg.stream_timestamps.get(key)
        ok = check(msgbuf, src_system, src_component)
        if not ok:
            if before is None:
                sg.stream_timestamps.pop(key, None)
            else:
                sg.stream_timestamps[key] = before
        return ok
    return checked


def settings_from(key_file: str, passphrase: str, required: bool | None, state_file: str,
                  link_id: int = 0) -> SigningSettings:
    """The settings of `[service] signing_*`; SigningError for a key file that is unusable."""
    if key_file and passphrase:
        raise SigningError("give signing_key_file or signing_passphrase, not both")
    key = (load_key_file(key_file) if key_file
           else key_from_passphrase(passphrase) if passphrase else None)
    return SigningSettings(key, True if required is None else bool(required),
                           Path(state_file).expanduser() if state_file else None, link_id)

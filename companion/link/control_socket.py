"""The companion's local control socket: how `ibvs engage/disengage/status/mode/arm/...` reach
a running companion, which owns the one link to the autopilot.

Where: a Unix stream socket at `$IBVS_CONTROL_SOCKET` if set, else
`$XDG_RUNTIME_DIR/ibvs/companion.sock`, else `/tmp/ibvs-$UID/companion.sock`. The directory is
created 0700 and the socket chmod 0600, and the server also checks the peer's uid
(SO_PEERCRED), so only the same user on the same machine can talk to it.

Protocol: JSON lines, UTF-8, one request and one response per line, any number per
connection, answered in order.

Request:   {"id": 7, "op": "<op>", "args": {...}}
Response:  {"id": 7, "ok": true,  "result": {...}}
           {"id": 7, "ok": false, "code": "<code>", "error": "<words for a pilot>"}

ops (the service registers the handlers it supports; `ping` and `ops` are built in):
  ping                         -> {"pong": true, "pid": <companion pid>}
  ops                          -> {"ops": [names]}
  status                       -> {"companion": {...service state...}, "link": {...}}
  engage / disengage           -> {"state": "...", "detail": "..."}  (refusal: code "refused")
  mode     {"name": "hold"}    -> a CommandResult as a dict (see CommandResult.to_dict): the
  arm      {"force": false}       autopilot's COMMAND_ACK result, its STATUSTEXTs, and whether
  disarm   {"force": false}       the HEARTBEAT confirmed the change
  takeoff  {"alt_m": 3.0}
  param_get {"name": "COM_OF_LOSS_T"} -> {"name", "value", "param_type"} (`ibvs check`)
  link_status                  -> MavlinkLink.snapshot() plus recent autopilot STATUSTEXTs
codes: "bad_request" (malformed JSON / missing op / bad args), "unknown_op", "refused" (the
handler said no, with the reason), "unavailable" (it cannot act yet, e.g. the companion has no
autopilot on its link), "error" (the handler failed), "timeout" (client side).

Lines are limited to 64 KiB; a malformed line gets a "bad_request" answer and the connection
stays open. Arguments are strictly typed (`OP_ARGS`): a boolean is a JSON boolean, a number a
JSON number, and an unknown or mistyped field is a "bad_request" that names it; nesting deeper
than `MAX_DEPTH` is refused before it is looked at.

One companion per socket: the server holds an exclusive lock (`<socket>.lock`, flock) for as
long as it listens, and only the holder of that lock may remove or replace the socket file. A
second companion fails to start, whatever the first one's state (busy, stalled, not
answering), instead of taking its socket over.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import json
import logging
import os
import socket
import stat
import struct
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from companion.link.timeouts import wait_within

log = logging.getLogger("companion.control")

MAX_LINE = 64 * 1024
MAX_DEPTH = 8  # requests are flat; anything deeper is refused unparsed
READ_ONLY_OPS = frozenset({"ping", "ops", "status"})
Handler = Callable[[dict[str, Any]], Awaitable[dict[str, Any]]]


class ControlRefused(Exception):
    """Raise from a handler to refuse a request; the message is shown to the user."""


class ControlUnavailable(Exception):
    """Raise from a handler when it cannot act yet (e.g. no autopilot on the link)."""


class ControlError(RuntimeError):
    """Client side: no companion, a broken connection or an error answer."""

    def __init__(self, message: str, code: str = "error") -> None:
        super().__init__(message)
        self.code = code


class _Args(BaseModel):
    """Strict request arguments: no coercion ("false" is not a boolean), no unknown fields."""

    model_config = ConfigDict(strict=True, extra="forbid", frozen=True)


class NoArgs(_Args):
    pass


class ForceArgs(_Args):
    force: bool = False


class ModeArgs(_Args):
    name: str = Field(min_length=1, max_length=32)


class TakeoffArgs(_Args):
    alt_m: float = Field(gt=0.0, le=1000.0, allow_inf_nan=False)


class ParamArgs(_Args):
    name: str = Field(min_length=1, max_length=16)  # MAVLink param ids are 16 chars


# The documented ops and their arguments. An op not listed here (a test's or an extension's)
# gets its arguments as a plain JSON object and checks them itself.
OP_ARGS: dict[str, type[_Args]] = {
    "ping": NoArgs, "ops": NoArgs, "status": NoArgs, "engage": NoArgs, "disengage": NoArgs,
    "link_status": NoArgs, "arm": ForceArgs, "disarm": ForceArgs, "mode": ModeArgs,
    "takeoff": TakeoffArgs, "param_get": ParamArgs,
}


def _describe_validation(op: str, exc: ValidationError) -> str:
    """The first problem in words a user can act on, naming the field."""
    err = exc.errors()[0]
    field = ".".join(str(part) for part in err.get("loc", ())) or "args"
    if err.get("type") == "extra_forbidden":
        allowed = ", ".join(OP_ARGS[op].model_fields) or "none"
        return f"{op}: unknown argument {field!r} (allowed: {allowed})"
    return f"{op}: argument {field!r}: {err.get('msg', 'invalid')} (got {err.get('input')!r})"


def _nesting_depth_exceeds(text: str, limit: int) -> bool:
    """Whether brackets nest deeper than `limit` (strings skipped): checked before parsing,
    so a hostile line cannot make the JSON parser recurse."""
    depth = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > limit:
                return True
        elif ch in "]}":
            depth -= 1
    return False


def default_socket_path() -> Path:
    """Where the companion listens (see the module docstring)."""
    env = os.environ.get("IBVS_CONTROL_SOCKET")
    if env:
        return Path(env)
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and os.path.isdir(runtime) and os.access(runtime, os.W_OK):
        return Path(runtime) / "ibvs" / "companion.sock"
    return Path(f"/tmp/ibvs-{os.getuid()}") / "companion.sock"


def _prepare_dir(path: Path) -> None:
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = path.parent.stat()
    if st.st_uid != os.getuid():
        raise ControlError(f"{path.parent} belongs to another user; refusing to use it")
    if st.st_mode & 0o077:
        os.chmod(path.parent, 0o700)


def _peer_uid(writer: asyncio.StreamWriter) -> int | None:
    sock = writer.get_extra_info("socket")
    if sock is None or not hasattr(socket, "SO_PEERCRED"):
        return None
    try:
        creds = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
        _pid, uid, _gid = struct.unpack("3i", creds)
        return uid
    except OSError:
        return None


class ControlServer:
    """The companion side: an asyncio Unix-socket server dispatching to registered handlers."""

    def __init__(self, path: str | os.PathLike | None = None) -> None:
        self.path = Path(path) if path is not None else default_socket_path()
        self._handlers: dict[str, Handler] = {}
        self._server: asyncio.AbstractServer | None = None
        self._lock_fd: int | None = None
        self.requests_served = 0
        # requests that act (everything but the read-only ping/ops/status), counted as they
        # are handed to their handler: a caller polling `status` can tell that its command
        # has reached the companion (the demo's lockstep orchestrator does)
        self.requests_dispatched = 0
        self.register("ping", self._ping)
        self.register("ops", self._ops)

    def register(self, op: str, handler: Handler) -> None:
        """`handler(args) -> result dict` (async). Raise ControlRefused to say no."""
        self._handlers[op] = handler

    async def _ping(self, args: dict[str, Any]) -> dict[str, Any]:
        return {"pong": True, "pid": os.getpid()}

    async def _ops(self, args: dict[str, Any]) -> dict[str, Any]:
        return {"ops": sorted(self._handlers)}

    @property
    def lock_path(self) -> Path:
        return self.path.with_name(self.path.name + ".lock")

    def _take_lock(self) -> None:
        """The exclusive, process-lifetime claim on this socket path (released by the kernel
        when the process dies, so a crashed companion never blocks the next one)."""
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise ControlError(f"another companion is already running (it holds "
                               f"{self.lock_path}); stop it first") from None
        self._lock_fd = fd

    def _release_lock(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing the descriptor drops the flock
            self._lock_fd = None

    async def start(self) -> None:
        """Listen. Raises ControlError if another companion holds this socket path."""
        _prepare_dir(self.path)
        self._take_lock()
        try:
            if self.path.exists() or self.path.is_symlink():
                if not stat.S_ISSOCK(self.path.lstat().st_mode):
                    raise ControlError(f"{self.path} exists and is not a socket; refusing to "
                                       "replace it (choose another control_socket path)")
                self.path.unlink()  # we hold the lock: this is a dead companion's socket
            self._server = await asyncio.start_unix_server(self._serve, path=str(self.path),
                                                           limit=MAX_LINE)
            os.chmod(self.path, 0o600)
        except BaseException:
            self._release_lock()
            raise
        log.info("control socket listening on %s", self.path)

    async def close(self) -> None:
        """Stop listening and remove our socket file (never another companion's: only the
        lock's holder removes it)."""
        if self._server is None:
            self._release_lock()
            return
        self._server.close()
        with contextlib.suppress(Exception):
            await self._server.wait_closed()
        self._server = None
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        self._release_lock()

    async def __aenter__(self) -> ControlServer:
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        uid = _peer_uid(writer)
        if uid is not None and uid != os.getuid():
            log.warning("control socket: refused a connection from uid %d", uid)
            writer.close()
            return
        try:
            while True:
                try:
                    line = await reader.readline()
                except (asyncio.LimitOverrunError, ValueError):
                    await self._write(writer, {"id": None, "ok": False, "code": "bad_request",
                                               "error": f"request longer than {MAX_LINE} bytes"})
                    break
                if not line:
                    break
                response = await self.handle_line(line)
                await self._write(writer, response)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    @staticmethod
    async def _write(writer: asyncio.StreamWriter, response: dict[str, Any]) -> None:
        writer.write(json.dumps(response, default=str).encode() + b"\n")
        await writer.drain()

    async def handle_line(self, line: bytes) -> dict[str, Any]:
        """One request line in, one response dict out (never raises)."""
        try:
            text = line.decode("utf-8")
            if _nesting_depth_exceeds(text, MAX_DEPTH):
                return {"id": None, "ok": False, "code": "bad_request",
                        "error": f"request nested deeper than {MAX_DEPTH} levels"}
            req = json.loads(text)
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
            return {"id": None, "ok": False, "code": "bad_request",
                    "error": f"not a JSON line: {exc}"}
        if not isinstance(req, dict) or not isinstance(req.get("op"), str):
            return {"id": None, "ok": False, "code": "bad_request",
                    "error": 'a request is a JSON object with an "op" string'}
        rid = req.get("id")
        if rid is not None and (isinstance(rid, bool) or not isinstance(rid, (int, str))):
            return {"id": None, "ok": False, "code": "bad_request",
                    "error": '"id" must be an integer or a string'}
        unknown = set(req) - {"id", "op", "args"}
        if unknown:
            return {"id": rid, "ok": False, "code": "bad_request",
                    "error": f"unknown request field(s): {', '.join(sorted(unknown))}"}
        op = req["op"]
        args = req.get("args", {})
        if not isinstance(args, dict):
            return {"id": rid, "ok": False, "code": "bad_request",
                    "error": '"args" must be a JSON object'}
        handler = self._handlers.get(op)
        if handler is None:
            return {"id": rid, "ok": False, "code": "unknown_op",
                    "error": f"this companion does not support {op[:40]!r}; it supports: "
                             f"{', '.join(sorted(self._handlers))}"}
        schema = OP_ARGS.get(op)
        if schema is not None:
            try:
                args = schema.model_validate(args).model_dump()
            except ValidationError as exc:
                return {"id": rid, "ok": False, "code": "bad_request",
                        "error": _describe_validation(op, exc)}
        self.requests_served += 1
        if req["op"] not in READ_ONLY_OPS:
            self.requests_dispatched += 1
        try:
            result = await handler(args)
        except ControlRefused as exc:
            return {"id": rid, "ok": False, "code": "refused", "error": str(exc)}
        except ControlUnavailable as exc:
            return {"id": rid, "ok": False, "code": "unavailable", "error": str(exc)}
        except (ValueError, TypeError, KeyError) as exc:
            return {"id": rid, "ok": False, "code": "bad_request", "error": str(exc)}
        except Exception as exc:
            log.exception("control handler %s failed", req["op"])
            return {"id": rid, "ok": False, "code": "error",
                    "error": f"{type(exc).__name__}: {exc}"}
        return {"id": rid, "ok": True, "result": result if result is not None else {}}


def register_link_commands(server: ControlServer, link: Any,
                           autopilot_wait_s: float = 5.0) -> None:
    """Forward mode / arm / disarm / takeoff / param_get / link_status to a `MavlinkLink`.

    The service may register its own handlers instead (for example to disengage first).
    Their arguments arrive checked and typed by the server (`OP_ARGS`), defaults filled in.
    """

    async def ready() -> None:
        """Commands need the autopilot: wait briefly for it (the companion may be starting)."""
        if link.identity is not None:
            return
        from companion.link.mavlink_link import LinkError
        try:
            await link.wait_autopilot(autopilot_wait_s)
        except LinkError as exc:
            raise ControlUnavailable(f"the companion has no autopilot on its link: {exc}"
                                     ) from None

    async def mode(args: dict[str, Any]) -> dict[str, Any]:
        await ready()
        name = args["name"]  # checked by the server against OP_ARGS
        from companion.link.modes import ModeError
        try:
            return (await link.set_mode(name)).to_dict()
        except ModeError as exc:
            raise ValueError(str(exc)) from None

    async def arm(args: dict[str, Any]) -> dict[str, Any]:
        await ready()
        return (await link.arm(force=args["force"])).to_dict()

    async def disarm(args: dict[str, Any]) -> dict[str, Any]:
        await ready()
        return (await link.disarm(force=args["force"])).to_dict()

    async def takeoff(args: dict[str, Any]) -> dict[str, Any]:
        await ready()
        return (await link.takeoff(args["alt_m"])).to_dict()

    async def param_get(args: dict[str, Any]) -> dict[str, Any]:
        name = args["name"]
        await ready()
        from companion.link.mavlink_link import ParamTimeout
        try:
            p = await link.param_get(name)
        except ParamTimeout as exc:
            raise ControlRefused(str(exc)) from None
        return {"name": p.name, "value": p.value, "param_type": p.param_type}

    async def link_status(args: dict[str, Any]) -> dict[str, Any]:
        snap = link.snapshot()
        snap["statustexts"] = link.statustexts()[-10:]
        return snap

    for op, fn in (("mode", mode), ("arm", arm), ("disarm", disarm), ("takeoff", takeoff),
                   ("param_get", param_get), ("link_status", link_status)):
        server.register(op, fn)


# ------------------------------------------------------------------------------ client


async def is_companion_running(path: str | os.PathLike | None = None,
                               timeout_s: float = 1.0) -> bool:
    """True when a companion answers on the control socket."""
    p = Path(path) if path is not None else default_socket_path()
    if not p.exists():
        return False
    try:
        async with ControlClient(p) as client:
            await client.request("ping", timeout_s=timeout_s)
        return True
    except ControlError:
        return False


class ControlClient:
    """The CLI side. `async with ControlClient() as c: await c.request("status")`."""

    def __init__(self, path: str | os.PathLike | None = None) -> None:
        self.path = Path(path) if path is not None else default_socket_path()
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._next_id = 1

    async def connect(self, timeout_s: float = 1.0) -> None:
        try:
            self._reader, self._writer = await wait_within(
                asyncio.open_unix_connection(str(self.path), limit=MAX_LINE), timeout_s)
        except (OSError, asyncio.TimeoutError) as exc:
            raise ControlError(f"no companion is listening on {self.path} ({exc})",
                               code="no_companion") from None

    async def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            with contextlib.suppress(Exception):
                await self._writer.wait_closed()
            self._writer = None

    async def __aenter__(self) -> ControlClient:
        await self.connect()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def request(self, op: str, args: dict[str, Any] | None = None,
                      timeout_s: float = 20.0) -> dict[str, Any]:
        """Send one request; return its `result`, or raise ControlError(code=...)."""
        if self._writer is None or self._reader is None:
            await self.connect()
        assert self._writer is not None and self._reader is not None
        rid = self._next_id
        self._next_id += 1
        line = json.dumps({"id": rid, "op": op, "args": args or {}}).encode() + b"\n"
        try:
            self._writer.write(line)
            await self._writer.drain()
            raw = await wait_within(self._reader.readline(), timeout_s)
        except asyncio.TimeoutError:
            raise ControlError(f"the companion did not answer {op!r} within {timeout_s:g} s",
                               code="timeout") from None
        except (OSError, ValueError) as exc:
            raise ControlError(f"control socket broke during {op!r}: {exc}") from None
        if not raw:
            raise ControlError(f"the companion closed the connection during {op!r}")
        try:
            resp = json.loads(raw)
        except json.JSONDecodeError:
            raise ControlError(f"the companion sent a malformed answer to {op!r}") from None
        if not resp.get("ok"):
            raise ControlError(str(resp.get("error", "unknown error")),
                               code=str(resp.get("code", "error")))
        result = resp.get("result", {})
        return result if isinstance(result, dict) else {"value": result}

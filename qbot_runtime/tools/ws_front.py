"""The live view's front door: a WebSocket upgrade is relayed only under the Origin rule (issue 22).

Why a front
-----------
A web page open in the operator's browser may open a WebSocket to any address, loopback
included: browsers apply no same-origin policy to WebSockets, they only tell the server who
opened the socket, in the upgrade request's ``Origin`` header. foxglove-sdk's server
(``foxglove.start_server``, 0.30) checks the subprotocol of an upgrade and nothing else, and
has no hook on the request's headers, so on its own any page could read the team's positions.

So :class:`~qbot_runtime.tools.live_view.LiveView` runs the sdk's server on an ephemeral
loopback port, with TLS and a certificate made for this run that nobody trusts
(:func:`ephemeral_certificate`): a browser's handshake with it fails, so no page can reach it
there. :class:`OriginFront` listens where the operator asked (``--web PORT``), reads each
request's head, applies :class:`OriginRule`, and only then opens the pinned TLS connection to
the sdk's server and relays bytes both ways unchanged. A refused client gets an HTTP 403 (400
for a request that is not a WebSocket upgrade) and the sdk never hears of it.

The rule
--------
- no ``Origin``: allowed. Browsers always send one on a WebSocket upgrade, so this is not a
  page: ``qbot live-view``, Foxglove desktop, a script;
- an ``Origin`` listed in ``origins`` (``qbot station --web-origin https://app.foxglove.dev``):
  allowed;
- an ``Origin`` equal to the ``Host`` the client connected to (scheme http or https, host and
  port, default ports filled in) *and* that Host names this machine's loopback (``localhost``,
  ``*.localhost``, 127.0.0.0/8, ``::1``), the address the front is bound to, or one of
  ``hosts``: allowed. The Host condition stops DNS rebinding: a page of attacker.example
  whose name was re-pointed to 127.0.0.1 sends ``Host: attacker.example:8765`` and
  ``Origin: http://attacker.example:8765``, which agree with each other;
- anything else, among it ``Origin: null``, two Origin or Host headers, an Origin that does not
  parse: 403.
"""

from __future__ import annotations

import asyncio
import collections
import ipaddress
import shutil
import ssl
import subprocess
import tempfile
import threading
from pathlib import Path

from qbot_runtime.errors import ConfigError

DEFAULT_PORTS = {"http": 80, "https": 443, "ws": 80, "wss": 443}
HEAD_LIMIT = 16384  #: bytes of a request head at most (a browser's upgrade is well under 2 kB)
HEAD_TIMEOUT = 10.0  #: s for the whole head to arrive
CONNECT_TIMEOUT = 10.0  #: s to reach the sdk's server
MAX_CLIENTS = 32  #: connections open at once; more get a 503
LOOPBACK_NAMES = ("localhost",)


def _port(text: str) -> int:
    if not (text.isascii() and text.isdigit()) or not 0 < int(text) < 65536:
        raise ValueError(f"bad port {text!r}")
    return int(text)


def split_host(text: str) -> tuple[str, int | None]:
    """``host[:port]`` (IPv6 in brackets) -> (lower-case host, port or None)."""
    text = text.strip()
    if text.startswith("["):
        end = text.find("]")
        if end < 0:
            raise ValueError(f"unclosed bracket in {text!r}")
        host, rest = text[1:end], text[end + 1:]
        if rest and not rest.startswith(":"):
            raise ValueError(f"junk after the address in {text!r}")
        port = _port(rest[1:]) if rest else None
        ipaddress.IPv6Address(host)
    else:
        host, sep, tail = text.rpartition(":")
        if not sep:
            host, port = text, None
        else:
            port = _port(tail)
        if ":" in host:
            raise ValueError(f"an IPv6 address needs brackets: {text!r}")
    if not host or any(c in host for c in "/?#@ \t\\"):
        raise ValueError(f"no host in {text!r}")
    return host.lower(), port


def parse_origin(text: str) -> tuple[str, str, int | None]:
    """``scheme://host[:port]`` -> (scheme, host, port with the scheme's default filled in)."""
    scheme, sep, rest = text.strip().partition("://")
    scheme = scheme.lower()
    if not sep or not scheme or not scheme.isascii() or not scheme[0].isalpha() \
            or any(not (c.isalnum() or c in "+-.") for c in scheme):
        raise ValueError(f"not an origin (scheme://host[:port]): {text!r}")
    if not rest or any(c in rest for c in "/?#@"):
        raise ValueError(f"an origin is scheme://host[:port], without a path: {text!r}")
    host, port = split_host(rest)
    return scheme, host, DEFAULT_PORTS.get(scheme) if port is None else port


def is_loopback_name(host: str) -> bool:
    """``localhost``, a name under ``.localhost`` (RFC 6761: never sent to DNS), an address of
    127.0.0.0/8 or ::1."""
    if host in LOOPBACK_NAMES or host.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class OriginRule:
    """Which WebSocket upgrades the live view takes (see the module docstring).

    Parameters
    ----------
    bind_host : str
        The address the front listens on; a ``Host`` naming it passes the rebinding check.
    origins : iterable of str
        Origins allowed besides none and same-origin, e.g. ``https://app.foxglove.dev``.
    hosts : iterable of str
        Host names besides loopback and ``bind_host`` a same-origin request may carry (the
        station's name on the lab network, e.g. ``station.lab``).
    """

    def __init__(self, bind_host: str = "127.0.0.1", origins=(), hosts=()):
        allowed = set()
        for text in origins:
            if text.strip().lower() == "null" or text.strip() == "*":
                raise ConfigError(f"{text!r} would let any page in (a sandboxed page's Origin is null): "
                                  "name the origin, e.g. https://app.foxglove.dev", key="web origin")
            try:
                allowed.add(parse_origin(text.strip().rstrip("/")))
            except ValueError as exc:
                raise ConfigError(str(exc), key="web origin") from None
        self.origins = frozenset(allowed)
        names = set()
        for text in hosts:
            try:
                name, _port = split_host(text)
            except ValueError as exc:
                raise ConfigError(str(exc), key="web host") from None
            names.add(name)
        bind = bind_host.strip().strip("[]").lower()
        try:
            if not ipaddress.ip_address(bind).is_unspecified:
                names.add(bind)
        except ValueError:
            names.add(bind)
        self.hosts = frozenset(names)

    def host_ok(self, host: str) -> bool:
        return is_loopback_name(host) or host in self.hosts

    def check(self, head: bytes) -> tuple[int, str] | None:
        """None if the request whose head (request line and headers, up to the blank line) is
        ``head`` may go through, else (HTTP status, reason)."""
        try:
            lines = head.decode("latin-1").split("\r\n")
        except UnicodeDecodeError:  # latin-1 decodes every byte; kept for clarity
            return 400, "undecodable request"
        parts = lines[0].split(" ")
        if len(parts) != 3 or parts[0] != "GET" or parts[2] != "HTTP/1.1":
            return 400, "not a WebSocket upgrade (GET ... HTTP/1.1)"
        headers: dict[str, list[str]] = collections.defaultdict(list)
        for line in lines[1:]:
            if not line:
                continue
            if line[0] in " \t":
                return 400, "folded header line"
            name, sep, value = line.partition(":")
            if not sep or not name or name != name.strip():
                return 400, "malformed header line"
            headers[name.lower()].append(value.strip())

        def tokens(name):
            return {t.strip().lower() for v in headers.get(name, ()) for t in v.split(",")}

        if "websocket" not in tokens("upgrade") or "upgrade" not in tokens("connection"):
            return 400, "not a WebSocket upgrade"
        sent = headers.get("origin", []) + headers.get("sec-websocket-origin", [])
        if not sent:
            return None  # not a browser
        if len(headers.get("origin", ())) > 1 or len(headers.get("sec-websocket-origin", ())) > 1 \
                or len(set(sent)) > 1:
            return 403, "more than one Origin"
        origin_text = sent[0]
        try:
            origin = parse_origin(origin_text)
        except ValueError:
            return 403, f"Origin {origin_text[:80]!r} is not allowed"
        if origin in self.origins:
            return None
        hosts = headers.get("host", [])
        if len(hosts) != 1:
            return 403, "a request with an Origin needs exactly one Host"
        try:
            host, port = split_host(hosts[0])
        except ValueError:
            return 403, "malformed Host"
        if origin[0] in ("http", "https") and origin[1:] == (host, DEFAULT_PORTS[origin[0]] if port is None else port):
            if self.host_ok(host):
                return None
            return 403, f"Host {host!r} is neither loopback nor this station (DNS rebinding?)"
        return 403, f"Origin {origin_text[:80]!r} is not allowed (qbot station --web-origin to allow one)"


def ephemeral_certificate() -> tuple[bytes, bytes]:
    """A self-signed certificate and its PKCS#8 key (PEM) for the sdk's loopback server, made
    by the ``openssl`` command (EC P-256, else RSA 2048), valid for 2 days. Nothing trusts it:
    it exists so that browsers cannot complete a handshake with that port."""
    exe = shutil.which("openssl")
    if exe is None:
        raise ConfigError("the live view needs the openssl command (it keeps browsers off the Foxglove "
                          "server's internal port); install openssl", key="web")
    last = ""
    for newkey in (["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1"], ["-newkey", "rsa:2048"]):
        with tempfile.TemporaryDirectory(prefix="qbot-live-view-") as tmp:
            key, cert = Path(tmp) / "key.pem", Path(tmp) / "cert.pem"
            try:
                done = subprocess.run([exe, "req", "-x509", *newkey, "-nodes", "-days", "2",
                                       "-subj", "/CN=qbot live view (loopback only)",
                                       "-keyout", str(key), "-out", str(cert)],
                                      stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60)
            except (OSError, subprocess.TimeoutExpired) as exc:
                last = str(exc)
                continue
            if done.returncode == 0 and key.exists() and cert.exists():
                key_pem, cert_pem = key.read_bytes(), cert.read_bytes()
                if b"BEGIN PRIVATE KEY" in key_pem:  # PKCS#8, as the sdk wants
                    return cert_pem, key_pem
                last = "openssl wrote a key that is not PKCS#8"
            else:
                last = done.stderr.strip().splitlines()[-1] if done.stderr.strip() else f"exit {done.returncode}"
    raise ConfigError(f"openssl could not make the live view's certificate: {last}", key="web")


class OriginFront:
    """Listens on ``host:port``, checks each upgrade with ``rule`` and relays the allowed ones to
    the TLS server at ``backend`` whose certificate is ``backend_cert`` (PEM, pinned).

    Runs an asyncio loop in a daemon thread of its own. ``port`` is the port bound (``port`` 0:
    any free one). Counters: ``relayed``, ``refused``; ``refusals`` keeps the last reasons.
    """

    def __init__(self, rule: OriginRule, backend: tuple[str, int], backend_cert: bytes, *,
                 host: str = "127.0.0.1", port: int = 8765):
        self.rule = rule
        self.backend = backend
        self._pin = ssl.PEM_cert_to_DER_cert(backend_cert.decode("ascii"))
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
        ctx.check_hostname = False  # the certificate is pinned below, byte for byte
        ctx.verify_mode = ssl.CERT_NONE
        self._ssl = ctx
        self.relayed = self.refused = 0
        self.refusals: collections.deque = collections.deque(maxlen=32)
        self._active = 0
        self._server = None
        self._loop = asyncio.new_event_loop()
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(host, port), name="live-view-front", daemon=True)
        self._thread.start()
        self._started.wait()
        if self._error is not None:
            self._thread.join()
            raise self._error
        self.port = self._server.sockets[0].getsockname()[1]

    # -- the loop's thread ----------------------------------------------------------------------
    def _run(self, host, port) -> None:
        loop = self._loop
        asyncio.set_event_loop(loop)
        try:
            self._server = loop.run_until_complete(
                asyncio.start_server(self._client, host, port, limit=HEAD_LIMIT))
        except BaseException as exc:  # noqa: BLE001 - handed to the constructor
            self._error = exc
            self._started.set()
            loop.close()
            return
        self._started.set()
        try:
            loop.run_forever()
        finally:
            tasks = [t for t in asyncio.all_tasks(loop) if not t.done()]
            for t in tasks:
                t.cancel()
            if tasks:
                loop.run_until_complete(asyncio.gather(*tasks, return_exceptions=True))
            loop.close()

    async def _respond(self, writer, status: int, reason: str) -> None:
        phrase = {400: "Bad Request", 403: "Forbidden", 431: "Request Header Fields Too Large",
                  502: "Bad Gateway", 503: "Service Unavailable"}[status]
        body = (reason + "\n").encode("utf-8", "replace")
        writer.write(f"HTTP/1.1 {status} {phrase}\r\nContent-Type: text/plain; charset=utf-8\r\n"
                     f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n".encode("ascii") + body)
        try:
            await asyncio.wait_for(writer.drain(), 5.0)
        except (OSError, asyncio.TimeoutError):
            pass

    def _refuse(self, status: int, reason: str) -> None:
        self.refused += 1
        self.refusals.append((status, reason))

    async def _client(self, reader, writer) -> None:
        backend = None
        self._active += 1
        try:
            if self._active > MAX_CLIENTS:
                self._refuse(503, "too many connections")
                await self._respond(writer, 503, "too many connections")
                return
            try:
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), HEAD_TIMEOUT)
            except asyncio.LimitOverrunError:
                self._refuse(431, "request head too long")
                await self._respond(writer, 431, "request head too long")
                return
            except (asyncio.IncompleteReadError, asyncio.TimeoutError, OSError):
                return
            verdict = self.rule.check(head[:-4])
            if verdict is not None:
                self._refuse(*verdict)
                await self._respond(writer, *verdict)
                return
            try:
                b_reader, backend = await asyncio.wait_for(
                    asyncio.open_connection(*self.backend, ssl=self._ssl, server_hostname=""), CONNECT_TIMEOUT)
                ssl_object = backend.get_extra_info("ssl_object")
                if ssl_object is None or ssl_object.getpeercert(binary_form=True) != self._pin:
                    raise ConnectionError("the live view's server showed another certificate")
            except (OSError, asyncio.TimeoutError, ssl.SSLError) as exc:
                self._refuse(502, f"live view server unreachable: {exc}")
                await self._respond(writer, 502, "live view server unreachable")
                return
            self.relayed += 1
            backend.write(head)  # the request as it came, and then whatever follows it
            await asyncio.gather(self._pipe(reader, backend), self._pipe(b_reader, writer))
        finally:
            self._active -= 1
            for w in (backend, writer):
                if w is not None:
                    w.close()

    @staticmethod
    async def _pipe(src, dst) -> None:
        try:
            while True:
                data = await src.read(65536)
                if not data:
                    break
                dst.write(data)
                await dst.drain()
        except (OSError, ssl.SSLError, asyncio.IncompleteReadError):
            pass
        finally:
            dst.close()  # the other direction ends with it

    # -- any thread ---------------------------------------------------------------------------
    def close(self) -> None:
        """Stop listening and drop every relayed connection. Idempotent."""
        loop = self._loop
        if self._server is None or loop.is_closed():
            return
        server, self._server = self._server, None

        def stop():
            server.close()
            loop.stop()

        try:
            loop.call_soon_threadsafe(stop)
        except RuntimeError:  # the loop closed meanwhile
            return
        self._thread.join(timeout=10)

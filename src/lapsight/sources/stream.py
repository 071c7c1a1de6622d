"""The TCP JPEG stream's sender: a camera beside the box trainer sends its frames to the tracking
computer.

The seed paper streams the camera as JPEG over TCP/IP; this is that stream. The sender
(:class:`StreamServer`, ``lapsight stream``) listens; every client that connects receives the
frames captured from then on, each a fixed 28-byte header followed by the JPEG bytes (the wire
format and its errors: :mod:`lapsight.sources.protocol`, docs/stream.md). Nothing is ever sent
from the client to the server. A slow client is given the newest frames; older ones are dropped
for it alone, and capture never waits for a client.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Generator, Iterable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from lapsight.sources.protocol import (
    _POLL_S,
    Pacer,
    StreamError,
    encode_frame,
    encode_jpeg,
    jpeg_size,
)

if TYPE_CHECKING:
    from lapsight.sources.live import LiveSource


# ----------------------------------------------------------------------------- server ----------
@dataclass(frozen=True, slots=True)
class ClientEvent:
    """A client connected, disconnected or was refused (``max_clients``); with its address,
    frames sent to it and dropped for it (it was slow) so far, and the reason it left."""

    kind: Literal["connect", "disconnect", "refused"]
    peer: str
    frames_sent: int = 0
    frames_dropped: int = 0
    reason: str | None = None

    @property
    def message(self) -> str:
        if self.kind == "connect":
            return f"client {self.peer} connected"
        if self.kind == "refused":
            return f"client {self.peer} refused: {self.reason}"
        return (
            f"client {self.peer} disconnected ({self.reason}): {self.frames_sent} frames sent, "
            f"{self.frames_dropped} dropped for it"
        )


@dataclass(frozen=True, slots=True)
class ServerStats:
    """Frames taken from the source, skipped (no image: a decode error), encoded bytes (sum),
    clients served since the start and connected now; ``error`` if the source failed."""

    frames_captured: int
    frames_skipped: int
    bytes_encoded: int
    clients_served: int
    clients_connected: int
    error: str | None


class _Client:
    """One connected client: a queue of the newest ``depth`` packets and a thread that sends
    them. Packets pushed while the queue is full push out the oldest (dropped for it)."""

    def __init__(self, sock: socket.socket, peer: str, depth: int) -> None:
        self.sock = sock
        self.peer = peer
        self.queue: deque[bytes] = deque(maxlen=depth)
        self.cond = threading.Condition()
        self.sent = 0
        self.dropped = 0
        self.finishing = False  # the source ended: send what is queued, then hang up
        self.aborted = False  # the server closes: hang up now
        self.thread: threading.Thread | None = None

    def push(self, packet: bytes) -> None:
        with self.cond:
            if len(self.queue) == self.queue.maxlen:
                self.dropped += 1
            self.queue.append(packet)
            self.cond.notify()

    def run(self) -> str:
        """Send until told to stop or the client goes; the reason it ended."""
        while True:
            with self.cond:
                self.cond.wait_for(lambda: self.queue or self.finishing or self.aborted)
                if self.aborted:
                    return "server closed"
                if not self.queue:
                    return "end of the source"
                packet = self.queue.popleft()
            try:
                self.sock.sendall(packet)
            except TimeoutError:
                return "it stopped reading"
            except (BrokenPipeError, ConnectionResetError):
                return "server closed" if self.aborted else "it closed the connection"
            except OSError as exc:
                return "server closed" if self.aborted else f"gone: {exc.strerror or exc}"
            self.sent += 1


class StreamServer:
    """Serve the frames of ``frames`` as the TCP JPEG stream to every client that connects.

    ``frames`` is any iterable of images (BGR uint8 (H, W, 3) arrays), of JPEGs (bytes, sent
    as they are: a camera that compresses itself, or a benchmark's sender that must not spend
    the cores it measures) or of frames with an ``image`` (a
    :class:`~lapsight.sources.video.Frame`, a :class:`~lapsight.sources.live.LiveFrame`); items
    without an image are skipped. A frame's
    own ``index`` and ``capture_time_s`` are sent when it has them, else the server's count and
    ``time.time()`` when it took the frame. ``realtime=True`` paces the iterable at ``fps``
    (default: its ``fps`` attribute, else 25), for a file; a camera paces itself.

    Each frame is JPEG-encoded once at ``jpeg_quality`` in the capture thread and handed to
    every client's queue of the newest ``client_buffer`` frames; a thread per client sends them,
    so a slow client never holds up capture or the others. ``wait_for_client`` holds the first
    frame until someone connects. ``send_buffer_bytes`` caps the kernel's send buffer of each
    client (None: the system's, up to megabytes), so that a client on a slow link lags by a few
    frames, not seconds, before frames are dropped for it. ``on_event`` is called (from a
    server thread) for each :class:`ClientEvent`. Port 0 picks a free port (:attr:`port` after
    :meth:`start`)."""

    def __init__(
        self,
        frames: Iterable,
        *,
        host: str = "127.0.0.1",
        port: int = 5555,
        jpeg_quality: int = 85,
        realtime: bool = False,
        fps: float | None = None,
        wait_for_client: bool = False,
        client_buffer: int = 2,
        max_clients: int = 8,
        client_timeout_s: float = 10.0,
        send_buffer_bytes: int | None = 256 * 1024,
        on_event: Callable[[ClientEvent], None] | None = None,
    ) -> None:
        if not 1 <= jpeg_quality <= 100:
            raise ValueError(f"JPEG quality must be 1..100, got {jpeg_quality}")
        if client_buffer < 1:
            raise ValueError(f"client_buffer must be at least 1 frame, got {client_buffer}")
        self.frames = frames
        self.host = host
        self.port = int(port)
        self.jpeg_quality = int(jpeg_quality)
        self.fps = fps or float(getattr(frames, "fps", None) or 25.0)
        self.realtime = realtime
        self.wait_for_client = wait_for_client
        self.client_buffer = int(client_buffer)
        self.max_clients = int(max_clients)
        self.client_timeout_s = float(client_timeout_s)
        self.send_buffer_bytes = send_buffer_bytes
        self.on_event = on_event
        self._stop = threading.Event()
        self._done = threading.Event()
        self._has_client = threading.Event()
        self._lock = threading.Lock()
        self._clients: list[_Client] = []
        self._listener: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._captured = self._skipped = self._bytes = self._served = 0
        self._error: str | None = None
        self._source_ended = False  # under _lock: no more frames; no new clients either
        self._owned: LiveSource | None = None  # closed with the server

    @classmethod
    def for_source(
        cls,
        spec: str,
        *,
        loop: bool = False,
        on_source_event: Callable[[str], None] | None = None,
        **kwargs: object,
    ) -> StreamServer:
        """A server of ``spec`` as ``lapsight stream`` serves it (SourceError if it cannot be
        opened): a video file or image folder played at its own frame rate (from the start
        again at its end with ``loop``; frame numbers go on counting), anything else (a camera,
        a URL, another stream) through a :class:`~lapsight.sources.live.LiveSource`, which
        reconnects and reports to ``on_source_event``. The server closes the source."""
        from lapsight.sources.live import LiveSource, source_kind
        from lapsight.sources.video import Frame, FrameSource

        if source_kind(spec) in ("file", "folder"):
            first = FrameSource(spec)

            def played() -> Iterator[Frame]:
                source, k = first, 0
                while True:
                    try:
                        for fr in source:
                            yield Frame(k, k / source.fps, fr.image, fr.error)
                            k += 1
                    finally:
                        source.close()
                    if not loop:
                        return
                    source = FrameSource(spec)

            # the generator is closed by the capture thread, which alone reads the file
            return cls(played(), realtime=True, fps=first.fps, **kwargs)  # type: ignore[arg-type]
        live = LiveSource(spec, on_event=on_source_event)
        server = cls(live, realtime=False, **kwargs)  # type: ignore[arg-type]
        server._owned = live
        return server

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> StreamServer:
        """Listen and start capturing (StreamError if the address cannot be bound)."""
        try:
            lsock = socket.create_server((self.host, self.port), reuse_port=False, backlog=8)
        except OSError as exc:
            raise StreamError(
                f"cannot listen on {self.host}:{self.port} ({exc.strerror or exc}); "
                "check the address, or choose another --port if this one is taken"
            ) from None
        lsock.settimeout(_POLL_S)
        self._listener = lsock
        self.port = lsock.getsockname()[1]
        for target, name in ((self._accept_loop, "accept"), (self._capture_loop, "capture")):
            th = threading.Thread(target=target, name=f"lapsight-stream-{name}", daemon=True)
            th.start()
            self._threads.append(th)
        return self

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the source has ended and every client has been sent its frames (True),
        or ``timeout`` s passed (False)."""
        return self._done.wait(timeout)

    def close(self) -> None:
        """Stop capturing, hang up every client and stop listening, promptly."""
        self._stop.set()
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            with c.cond:
                c.aborted = True
                c.cond.notify()
            with contextlib.suppress(OSError):
                c.sock.shutdown(socket.SHUT_RDWR)  # unblocks a sendall to a client not reading
        if self._owned is not None:
            self._owned.close()  # also ends a capture thread waiting for its next frame
        for th in [*self._threads, *(c.thread for c in clients if c.thread)]:
            if th is not threading.current_thread():
                th.join(timeout=1.0)
        self._done.set()

    def __enter__(self) -> StreamServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def address(self) -> str:
        """Where clients connect: ``tcp://HOST:PORT``."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"tcp://{host}:{self.port}"

    def stats(self) -> ServerStats:
        with self._lock:
            return ServerStats(
                self._captured,
                self._skipped,
                self._bytes,
                self._served,
                len(self._clients),
                self._error,
            )

    def client_drops(self) -> dict[str, int]:
        """Frames dropped so far for each connected client (it read slower than capture)."""
        with self._lock:
            return {c.peer: c.dropped for c in self._clients}

    # -- threads -----------------------------------------------------------------------------
    def _emit(self, event: ClientEvent) -> None:
        if self.on_event is not None:
            self.on_event(event)

    def _accept_loop(self) -> None:
        # Only this thread closes the listener: closing a socket another thread is blocked on
        # could hand its file descriptor to a new socket under it.
        assert self._listener is not None
        with self._listener as lsock:
            while not self._stop.is_set():
                with self._lock:
                    if self._source_ended:
                        return
                try:
                    conn, addr = lsock.accept()
                except TimeoutError:
                    continue
                self._admit(conn, addr)

    def _admit(self, conn: socket.socket, addr: tuple) -> None:
        peer = f"{addr[0]}:{addr[1]}"
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(self.client_timeout_s)
        if self.send_buffer_bytes:
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.send_buffer_bytes)
        client = _Client(conn, peer, self.client_buffer)
        client.thread = threading.Thread(
            target=self._client_loop, args=(client,), name="lapsight-stream-client", daemon=True
        )
        with self._lock:
            refused = (
                "the source has ended"
                if self._source_ended
                else f"already {self.max_clients} clients"
                if len(self._clients) >= self.max_clients
                else None
            )
            if refused is None:
                self._clients.append(client)
                self._served += 1
        if refused is not None:
            conn.close()
            self._emit(ClientEvent("refused", peer, reason=refused))
            return
        self._emit(ClientEvent("connect", peer))
        client.thread.start()
        self._has_client.set()

    def _client_loop(self, client: _Client) -> None:
        reason = client.run()
        with self._lock:
            self._clients.remove(client)
            done = not self._clients and self._source_ended
        if reason == "end of the source":
            with contextlib.suppress(OSError):
                client.sock.shutdown(socket.SHUT_WR)  # an orderly end after the last frame
        client.sock.close()
        self._emit(ClientEvent("disconnect", client.peer, client.sent, client.dropped, reason))
        if done:
            self._done.set()

    def _capture_loop(self) -> None:
        pacer = Pacer(self.fps) if self.realtime else None
        try:
            if self.wait_for_client:
                while not self._has_client.wait(_POLL_S):
                    if self._stop.is_set():
                        return
            for n, item in enumerate(self.frames):
                if self._stop.is_set():
                    break
                if pacer is not None and not pacer.wait(self._stop):
                    break
                self._publish(n, item)
        except Exception as exc:  # a source that fails mid-way: report it, end cleanly
            with self._lock:
                self._error = f"the source failed: {exc}"
        finally:
            if isinstance(self.frames, Generator):
                self.frames.close()  # runs its clean-up (closes a file) in the thread reading it
            with self._lock:  # the accept thread sees this and stops listening
                self._source_ended = True
                clients = list(self._clients)
            for c in clients:
                with c.cond:
                    c.finishing = True
                    c.cond.notify()
            if not clients:
                self._done.set()

    def _publish(self, n: int, item: object) -> None:
        image: np.ndarray | None
        if isinstance(item, bytes | bytearray):  # a JPEG encoded already: sent as it is
            size = jpeg_size(item)
            with self._lock:
                self._captured += 1
                if size is None:
                    self._skipped += 1
                    return
                self._bytes += len(item)
                clients = list(self._clients)
            packet = encode_frame(bytes(item), time.time(), n, *size)
            for c in clients:
                c.push(packet)
            return
        if isinstance(item, np.ndarray):
            image, index, t = item, n, None
        else:
            image = getattr(item, "image", None)
            index = getattr(item, "index", n)
            t = getattr(item, "capture_time_s", None)
        if t is None:
            t = time.time()
        if image is None:
            with self._lock:
                self._captured += 1
                self._skipped += 1
            return
        jpeg = encode_jpeg(image, self.jpeg_quality)
        h, w = image.shape[:2]
        packet = encode_frame(jpeg, t, int(index), w, h)
        with self._lock:
            self._captured += 1
            self._bytes += len(jpeg)
            clients = list(self._clients)
        for c in clients:
            c.push(packet)

"""`planner serve --foxglove`: the live view, a Foxglove WebSocket server fed what the log records.

The server is foxglove-sdk's (PyPI `foxglove-sdk`, the optional extra `live`): it speaks the
Foxglove WebSocket protocol (subprotocol `foxglove.sdk.v1`, the renamed `foxglove.websocket.v1`)
from its own threads. `LiveView.publish` is the recorder's subscriber (`Recorder(on_record=...)`):
every location, GeoJSON and event message the log gets is handed over as the same JSON bytes on
a channel of the same topic and schema, so the live view and the log cannot disagree. MAVLink
frames stay in the log only.

Never in the mission's way: `publish` is a non-blocking hand-over to the server's queue (a
client that reads too slowly loses its oldest messages, `message_backlog_size`, and one that
stops reading is dropped by the server), and any error it meets is counted, never raised. A
client that connects late gets the last message of each topic it subscribes to (the map area,
the paths, the searched area, the last position), so it sees the mission at once.
"""

from __future__ import annotations

import threading
from typing import Any

from mission_io.recorder import schema_data
from planner.errors import PlannerError

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "LiveView", "live_topic"]

DEFAULT_HOST = "127.0.0.1"  # nothing listens beyond this host unless the user names an address
DEFAULT_PORT = 8765  # Foxglove's default WebSocket port
MESSAGE_BACKLOG = 1024  # per client: the oldest message is dropped beyond it
RESEND_DELAY_S = 0.05  # a new subscriber gets the topic's last message this long after it subscribed


def live_topic(topic: str) -> bool:
    """Whether a recorded topic goes to the live view: all but the MAVLink frames."""
    return not topic.startswith("/mavlink/")


class LiveView:
    """A running Foxglove WebSocket server on ``host:port`` (0: the OS chooses; see `port`)."""

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        name: str = "planner serve",
        topics: dict[str, str] | None = None,
    ) -> None:
        try:
            import foxglove
            from foxglove.websocket import ServerListener
        except ImportError:
            raise PlannerError(
                "--foxglove needs the foxglove-sdk package: pip install 'decsmu-planner[live]'"
            ) from None
        if not 0 <= port <= 65535:
            raise PlannerError(f"--foxglove {port}: a port is 0 (the OS chooses) to 65535")
        self._foxglove = foxglove
        self._context = foxglove.Context()  # our own: channels of another server in this process stay apart
        self._channels: dict[str, Any] = {}
        self._latest: dict[str, tuple[bytes, int]] = {}  # topic -> (data, log time): for a late subscriber
        self._lock = threading.Lock()
        self.published = 0
        self.errors = 0
        self.last_error: str | None = None
        # Channels known before the server starts are advertised with the server's hello: a client
        # that subscribes the instant a channel is advertised later can be told "unknown channel"
        # by foxglove-sdk 0.30 (its advertise reaches the wire before the client's table has it).
        for topic, schema_name in (topics or {}).items():
            self._channel(topic, schema_name)
        view = self

        class _Listener(ServerListener):
            def on_subscribe(self, client: Any, channel: Any) -> None:
                # Deferred: the SDK calls this before the new subscriber's sink is registered.
                timer = threading.Timer(RESEND_DELAY_S, view._resend, args=(channel.topic,))
                timer.daemon = True
                timer.start()

        try:
            self._server = foxglove.start_server(
                name=name,
                host=host,
                port=port,
                context=self._context,
                server_listener=_Listener(),
                message_backlog_size=MESSAGE_BACKLOG,
            )
        except Exception as exc:  # the SDK raises RuntimeError("FoxgloveError: Failed to bind port: ...")
            reason = str(exc).removeprefix("FoxgloveError: ")
            raise PlannerError(f"--foxglove {host}:{port}: cannot listen there ({reason})") from None
        self.host = host
        self.port = int(self._server.port)
        self._closed = False

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def publish(self, topic: str, schema_name: str, data: bytes, log_time_ns: int) -> None:
        """The recorder's subscriber: hand one recorded message to the server (never blocks, never raises)."""
        if self._closed or not live_topic(topic):
            return
        try:
            channel = self._channels.get(topic) or self._channel(topic, schema_name)
            with self._lock:
                self._latest[topic] = (data, log_time_ns)
            channel.log(data, log_time=log_time_ns)
            self.published += 1
        except Exception as exc:  # the mission goes on without its live view
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"

    def _channel(self, topic: str, schema_name: str) -> Any:
        schema = self._foxglove.Schema(name=schema_name, encoding="jsonschema", data=schema_data(schema_name))
        channel = self._foxglove.Channel(topic, schema=schema, message_encoding="json", context=self._context)
        self._channels[topic] = channel
        return channel

    def _resend(self, topic: str) -> None:
        """A client subscribed (server thread): give it the topic's last message at once."""
        with self._lock:
            latest = self._latest.get(topic)
        channel = self._channels.get(topic)
        if latest is None or channel is None or self._closed:
            return
        try:
            channel.log(latest[0], log_time=latest[1])
        except Exception as exc:
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"

    def close(self) -> None:
        """Stop the server (its clients are disconnected); idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._server.stop()
        finally:
            for channel in self._channels.values():
                channel.close()

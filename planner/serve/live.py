"""`planner serve --foxglove`: the live view, a Foxglove WebSocket server fed what the log records.

The server is foxglove-sdk's (PyPI `foxglove-sdk`, the optional extra `live`): it speaks the
Foxglove WebSocket protocol (subprotocol `foxglove.sdk.v1`, the renamed `foxglove.websocket.v1`)
from its own threads. `LiveView.publish` is the recorder's subscriber (`Recorder(on_record=...)`):
every location, GeoJSON and event message the log gets is handed over as the same JSON bytes on
a channel of the same topic and schema, so the live view and the log cannot disagree. MAVLink
frames stay in the log only.

Never in the mission's way: `publish` appends to a queue (no lock, no thread woken; ~1 us) that
a thread of ours hands to the SDK every `PUMP_INTERVAL_S` (the SDK's log call wakes its server
threads: 30-130 us each on 2 busy cores when made one by one from the loop). A client that reads
too slowly loses its oldest messages (`MESSAGE_BACKLOG`), one that stops reading is dropped by
the server, a queue the pump cannot keep up with loses its oldest (`dropped`), and any error is
counted, never raised. A client that connects late gets the last message of each topic it
subscribes to (the map area, the paths, the searched area, the last position), so it sees the
mission at once.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

from mission_io.recorder import schema_data
from planner.errors import PlannerError

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "LiveView", "live_topic"]

DEFAULT_HOST = "127.0.0.1"  # nothing listens beyond this host unless the user names an address
DEFAULT_PORT = 8765  # Foxglove's default WebSocket port
MESSAGE_BACKLOG = 1024  # per client: the oldest message is dropped beyond it
RESEND_DELAY_S = 0.05  # a new subscriber gets the topic's last message this long after it subscribed
PUMP_INTERVAL_S = 0.02  # the queue goes to the server this often
QUEUE_LIMIT = 100_000  # messages waiting for the pump; beyond it the oldest are dropped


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
            from foxglove.websocket import ServerListener

            import foxglove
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
        self._queue: deque[tuple[Any, bytes, int]] = deque()  # (channel, data, log time), for the pump
        self._resends: deque[tuple[float, str]] = deque()  # (due, topic): a client subscribed
        self._stop = threading.Event()
        self._closed = False
        self.published = 0  # handed to the server
        self.dropped = 0
        self.errors = 0
        self.last_error: str | None = None
        # Channels known before the server starts are advertised with the server's hello: a client
        # that subscribes the instant a channel is advertised later can be told "unknown channel"
        # by foxglove-sdk 0.30 (its advertise reaches the wire before the client's table has it).
        for topic, schema_name in (topics or {}).items():
            self._channel(topic, schema_name)
        resends = self._resends

        class _Listener(ServerListener):
            def on_subscribe(self, client: Any, channel: Any) -> None:
                # Deferred: the SDK calls this before the new subscriber's sink is registered.
                resends.append((time.monotonic() + RESEND_DELAY_S, channel.topic))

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
        self._pump_thread = threading.Thread(target=self._pump, name="foxglove-live", daemon=True)
        self._pump_thread.start()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def publish(self, topic: str, schema_name: str, data: bytes, log_time_ns: int) -> None:
        """The recorder's subscriber: queue one recorded message for the server (never blocks, never raises)."""
        if self._closed or not live_topic(topic):
            return
        try:
            channel = self._channels.get(topic) or self._channel(topic, schema_name)
            self._latest[topic] = (data, log_time_ns)
            if len(self._queue) >= QUEUE_LIMIT:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append((channel, data, log_time_ns))
        except Exception as exc:  # the mission goes on without its live view
            self._failed(exc)

    def _channel(self, topic: str, schema_name: str) -> Any:
        schema = self._foxglove.Schema(name=schema_name, encoding="jsonschema", data=schema_data(schema_name))
        channel = self._foxglove.Channel(topic, schema=schema, message_encoding="json", context=self._context)
        self._channels[topic] = channel
        return channel

    def _failed(self, exc: Exception) -> None:
        self.errors += 1
        self.last_error = f"{type(exc).__name__}: {exc}"

    def _pump(self) -> None:
        """Our thread: hand the queue to the server, and each late subscriber its topics' last message."""
        while not self._stop.wait(PUMP_INTERVAL_S):
            self._drain()
        self._drain()

    def _drain(self) -> None:
        queue, resends = self._queue, self._resends
        while queue:
            channel, data, log_time_ns = queue.popleft()
            try:
                channel.log(data, log_time=log_time_ns)
                self.published += 1
            except Exception as exc:
                self._failed(exc)
        now = time.monotonic()
        while resends and resends[0][0] <= now:
            topic = resends.popleft()[1]
            latest, channel = self._latest.get(topic), self._channels.get(topic)
            if latest is not None and channel is not None:
                try:
                    channel.log(latest[0], log_time=latest[1])
                except Exception as exc:
                    self._failed(exc)

    def close(self) -> None:
        """Send what is queued, stop the server (its clients are disconnected); idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._pump_thread.join()
        try:
            self._server.stop()
        finally:
            for channel in self._channels.values():
                channel.close()


VEHICLE_COLORS = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#bfef45")


def layout_json(n_vehicles: int = len(VEHICLE_COLORS)) -> str:
    """The Foxglove layout shipped as foxglove/decsmu-layout.json: a Map of the vehicles
    (`/vehicle/{sysid}/location`, whole tracks), the mission area, the searched area and the paths;
    a Plot of coverage per stage; the last status."""
    import foxglove.layouts as fl

    vehicles = {
        f"/vehicle/{sysid}/location": VEHICLE_COLORS[(sysid - 1) % len(VEHICLE_COLORS)]
        for sysid in range(1, n_vehicles + 1)
    }
    map_panel = fl.MapPanel(
        title="vehicles, mission area, searched area, paths",
        config=fl.MapConfig(
            layer="map",
            topic_colors={**vehicles, "/map/area": "#1f77b4", "/map/searched": "#222222", "/plan/paths": "#ff7f0e"},
            topic_config={topic: fl.MapTopicSettings(history_mode="all") for topic in vehicles},
        ),
    )
    plot = fl.PlotPanel(
        title="coverage",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value="/planner/stage.coverage", label="coverage at each stage end", enabled=True),
                fl.PlotSeries(value="/planner/status.vehicles_alive", label="vehicles alive", enabled=False),
            ],
            min_y_value=0,
            max_y_value=1,
            show_legend=True,
            x_axis_val="timestamp",
            time_window_mode="automatic",
        ),
    )
    status = fl.RawMessagesPanel(title="status", config=fl.RawMessagesConfig(topic_path="/planner/status"))
    layout = fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=2, content=map_panel),
                fl.SplitItem(
                    proportion=1,
                    content=fl.SplitContainer(
                        direction="column",
                        items=[fl.SplitItem(proportion=1, content=plot), fl.SplitItem(proportion=1, content=status)],
                    ),
                ),
            ],
        )
    )
    return layout.to_json()


if __name__ == "__main__":  # python -m planner.serve.live > foxglove/decsmu-layout.json
    import json
    import sys

    json.dump(json.loads(layout_json()), sys.stdout, indent=2)
    sys.stdout.write("\n")

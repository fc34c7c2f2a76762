"""A live view of a running session: its topics served over the Foxglove WebSocket protocol.

:class:`LiveView` is a Foxglove SDK WebSocket server (``foxglove-sdk``, the ``deploy`` extra) on
127.0.0.1 only: the session's recorder hands it every message it records, with the topic, schema and
bytes it records, and a connected Foxglove app ("Open connection", ``ws://127.0.0.1:PORT``) shows them as
they happen; the recording is unchanged. JSON channels carry their ``jsonschema`` schema (Foxglove's
well-known ``foxglove.*`` names, which its panels key on); wire-message channels carry the recording's
message encoding and schema (the wire format's spec). A channel is advertised when its first message
is published, and a client receives what is published after it subscribed (a live view, not a replay:
``rsdfm replay`` and the MCAP file are for that).
"""

from __future__ import annotations

from typing import Any

from rsdfm import codec
from rsdfm.deploy import require_extra

#: The only interface the server listens on: a view of a swarm is for this machine alone.
HOST = "127.0.0.1"
JSON_ENCODING, JSONSCHEMA_ENCODING = "json", "jsonschema"


class LiveView:
    """A Foxglove WebSocket server of one session's topics; a context manager that stops it on exit.

    Args:
        name: the server name the app shows.
        port: TCP port on 127.0.0.1 (0: any free one, see :attr:`port`).

    Raises:
        UsageError: ``foxglove-sdk`` is not installed (one line saying what to install).
    """

    def __init__(self, name: str, port: int) -> None:
        foxglove = require_extra("foxglove", "the live view (--live)")
        self._foxglove = foxglove
        self._context = foxglove.Context()  # this view's channels only, whatever else logs in the process
        self._channels: dict[str, Any] = {}
        self._server = foxglove.start_server(name=name, host=HOST, port=port, context=self._context)

    @property
    def port(self) -> int:
        return int(self._server.port)

    @property
    def url(self) -> str:
        """The address to give Foxglove's "Open connection"."""
        return f"ws://{HOST}:{self.port}"

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop serving (the clients see the connection close)."""
        self._server.stop()

    def json(self, topic: str, schema_name: str, schema_json: str, payload: bytes, log_time_ns: int) -> None:
        """A JSON message on ``topic``, whose ``jsonschema`` schema ``schema_name`` is ``schema_json``."""
        schema = (schema_name, JSONSCHEMA_ENCODING, schema_json.encode())
        self._channel(topic, JSON_ENCODING, schema).log(payload, log_time=log_time_ns)

    def wire(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """A wire message on ``topic``, with the recording's message encoding and schema (the spec)."""
        schema = (codec.COLLAB_SCHEMA_NAME, codec.COLLAB_SCHEMA_ENCODING, codec.COLLAB_SCHEMA_DATA.encode())
        self._channel(topic, codec.MESSAGE_ENCODING, schema).log(data, log_time=log_time_ns)

    def _channel(self, topic: str, message_encoding: str, schema: tuple[str, str, bytes]) -> Any:
        channel = self._channels.get(topic)
        if channel is None:
            name, encoding, data = schema
            channel = self._foxglove.Channel(
                topic,
                schema=self._foxglove.Schema(name=name, encoding=encoding, data=data),
                message_encoding=message_encoding,
                context=self._context,
            )
            self._channels[topic] = channel
        return channel

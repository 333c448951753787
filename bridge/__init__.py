"""pinfactory bridge: the wire protocol between edge devices and the policy server.

Packets and codecs (``bridge.packets``, ``bridge.codecs``), framing
(``bridge.framing``), authentication (``bridge.auth``) and asyncio transports over TCP,
Unix domain sockets and UDP (``bridge.server``, ``bridge.client``, ``bridge.udp``) and NATS
(``bridge.nats_transport``), each picked by name from one registry (``bridge.transports``).
The byte layout is specified in docs/protocol.md.
"""

from .auth import Authenticator, KeyStore, auth_response, generate_key
from .client import Connection, connect_tcp, connect_unix
from .codecs import (
    ActionKind,
    ActionValue,
    FeatureMap,
    Frame,
    Observation,
    ObservationKind,
    PixelFormat,
    Vector,
)
from .errors import (
    FINAL_CODES,
    AccessRefused,
    ConnectionClosed,
    ErrorCode,
    ProtocolError,
    RemoteError,
)
from .framing import StreamDecoder, decode_datagram
from .packets import (
    MAX_PAYLOAD,
    PROTOCOL_VERSION,
    Action,
    BundleClaim,
    Bye,
    Control,
    Data,
    Error,
    Heartbeat,
    Hello,
    HelloStage,
    Packet,
    PacketType,
    decode_payload,
    encode,
)
from .server import Server, serve_tcp, serve_unix
from .session import ServerOptions, ServerSession
from .transports import (
    TRANSPORTS,
    Endpoint,
    Transport,
    get_transport,
    register_transport,
    transport_names,
)
from .udp import MAX_DATAGRAM_PAYLOAD, UdpServer, connect_udp, serve_udp

__all__ = [
    "FINAL_CODES",
    "MAX_DATAGRAM_PAYLOAD",
    "MAX_PAYLOAD",
    "PROTOCOL_VERSION",
    "TRANSPORTS",
    "AccessRefused",
    "Action",
    "ActionKind",
    "ActionValue",
    "Authenticator",
    "BundleClaim",
    "Bye",
    "Connection",
    "ConnectionClosed",
    "Control",
    "Data",
    "Endpoint",
    "Error",
    "ErrorCode",
    "FeatureMap",
    "Frame",
    "Heartbeat",
    "Hello",
    "HelloStage",
    "KeyStore",
    "Observation",
    "ObservationKind",
    "Packet",
    "PacketType",
    "PixelFormat",
    "ProtocolError",
    "RemoteError",
    "Server",
    "ServerOptions",
    "ServerSession",
    "StreamDecoder",
    "Transport",
    "UdpServer",
    "Vector",
    "auth_response",
    "connect_tcp",
    "connect_udp",
    "connect_unix",
    "decode_datagram",
    "decode_payload",
    "encode",
    "generate_key",
    "get_transport",
    "register_transport",
    "serve_tcp",
    "serve_udp",
    "serve_unix",
    "transport_names",
]

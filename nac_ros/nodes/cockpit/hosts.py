"""Which requests a cockpit serves: the names in a ``Host`` header (the DNS-rebinding guard), the
``Origin`` of a websocket, and one log line (not a traceback) for a malformed request."""
from __future__ import annotations

import ipaddress
import logging
from urllib.parse import urlsplit

from aiohttp.http_exceptions import HttpProcessingError
from rclpy.node import Node

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")  # the Host names a cockpit always serves ([::1] in a header)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def same_origin(origin: str | None, host_header: str | None) -> bool:
    """A websocket is accepted from the page this server served (or a client that sends no Origin):
    another web site open in the same browser must not drive the car or start recordings."""
    if origin is None:
        return True
    return bool(host_header) and urlsplit(origin).netloc == host_header


def served_host(host_header: str | None, bound_host: str, port: int) -> bool:
    """Whether a request's ``Host`` header names this cockpit: a loopback name or the bound address (any
    IP address when bound to a wildcard: no DNS name can be rebound onto an address literal), with the
    port it listens on (or none on port 80). The DNS-rebinding guard of every request."""
    if not host_header:
        return False
    try:
        parts = urlsplit(f"//{host_header}")
        name, header_port = parts.hostname, parts.port
    except ValueError:  # a port that is no number, an unclosed [ ...
        return False
    if name is None or parts.netloc != host_header or "@" in host_header:  # a path, a query, user info
        return False
    if (header_port if header_port is not None else 80) != port:
        return False
    bound = bound_host.strip("[]").lower()
    if name in LOOPBACK_NAMES or name == bound:
        return True
    return _is_ip(name) and _is_ip(bound) and ipaddress.ip_address(bound).is_unspecified


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


def url_of(host: str, port: int) -> str:
    return f"http://[{host}]:{port}/" if ":" in host else f"http://{host}:{port}/"


class MalformedRequestLog(logging.Filter):
    """aiohttp logs a malformed request (no Host header, a garbled request line) with a traceback: that is
    the client's fault and gets one line in the node's log instead; anything else (a bug here) keeps its
    traceback."""

    def __init__(self, node: Node) -> None:
        super().__init__()
        self.node = node

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, HttpProcessingError):
            self.node.get_logger().warn(f"refused a malformed HTTP request: {' '.join(str(exc).split())[:200]}",
                                        throttle_duration_sec=10.0)
            return False
        return True

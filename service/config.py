"""``ServeConfig``: the settings of ``vpr-serve`` (``vpr.service.server``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from vpr.service import protocol as P

DEFAULT_BIND = P.DEFAULT_BIND


@dataclass(frozen=True)
class ServeConfig:
    """The settings of ``vpr-serve``: the socket, the workers and their queue, the request limits, what a
    query does and how the log is rate-limited."""

    bind: str = DEFAULT_BIND
    workers: int = 2
    k: int = 5  # matches per query when the request names no k
    onnx_threads: int = 1  # onnxruntime threads per worker
    limits: P.Limits = field(default_factory=P.Limits)
    curve_secret_file: Path | None = None  # the server's secret key file (zmq.auth format)
    curve_clients: Path | None = None  # folder of allowed client public keys (*.key)
    latency_window: int = 10_000  # requests kept for the stats percentiles
    verify: bool = True  # geometric verification of query matches (False: the embedding alone, --no-verify)
    max_queue: int = 64  # requests waiting for a worker, over all clients; more get ``busy`` at once
    max_queue_per_client: int = 8  # requests waiting for a worker from one connection; more get ``busy``
    stop_grace_s: float = 1.0  # on stop: how long the requests being worked on may take to be answered
    log_burst: int = 5  # warnings of one kind (an error code, CURVE denials) logged per log_window_s
    log_window_s: float = 10.0

    def __post_init__(self) -> None:
        for name in ("workers", "max_queue", "max_queue_per_client", "log_burst"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ServeConfig.{name} must be a positive integer, got {value!r}")
        for name in ("stop_grace_s", "log_window_s"):
            if not getattr(self, name) > 0:
                raise ValueError(
                    f"ServeConfig.{name} must be a positive number of seconds, got {getattr(self, name)!r}"
                )
        if self.curve_clients is not None and self.curve_secret_file is None:
            raise ValueError(
                "--curve-clients needs --curve-secret-file (the server's secret key): without it the server "
                "would serve plaintext to anyone; give both, or neither"
            )

"""How a client proves who it is to a dice server: a bearer token and/or TLS.

A server started with `[[auth.tokens]]` in its `--config` file refuses calls without a
token (`UNAUTHENTICATED`) or with a token whose role lacks the right
(`PERMISSION_DENIED`); one with `[tls]` speaks only TLS.

Example:
    >>> creds = Credentials(token="0123456789abcdef", root_certificates=b"...")  # doctest: +SKIP
    >>> agent = Agent(address, "my-agent", credentials=creds)                    # doctest: +SKIP

`Credentials.from_env()` reads `DICE_TOKEN`, `DICE_TLS_CA`, `DICE_TLS_CERT` and
`DICE_TLS_KEY` (the last three are PEM file paths), which is what the `dice-rl` CLI uses.
"""

from __future__ import annotations

import collections
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc

__all__ = ["Credentials", "make_channel"]


@dataclass(frozen=True)
class Credentials:
    """A bearer token and TLS material for one server.

    Attributes:
        token: Sent as `authorization: Bearer <token>` on every call.
        tls: Speak TLS. Implied by any of the PEM fields below.
        root_certificates: PEM CA(s) that signed the server's certificate (None: the
            system's trust store).
        private_key: PEM key of this client, for servers that require client certificates.
        certificate_chain: PEM certificate chain of this client.
        server_name: Name to check the server certificate against, when it differs from
            the host in the address.
    """

    token: str | None = None
    tls: bool = False
    root_certificates: bytes | None = None
    private_key: bytes | None = None
    certificate_chain: bytes | None = None
    server_name: str | None = None

    def __repr__(self) -> str:  # never print the secret
        return (
            f"Credentials(token={'<redacted>' if self.token else None}, tls={self.uses_tls}, "
            f"client_cert={self.certificate_chain is not None})"
        )

    @property
    def uses_tls(self) -> bool:
        """Whether the channel is TLS."""
        return self.tls or any(
            v is not None
            for v in (self.root_certificates, self.private_key, self.certificate_chain)
        )

    @classmethod
    def from_files(
        cls,
        *,
        token: str | None = None,
        ca: str | os.PathLike[str] | None = None,
        cert: str | os.PathLike[str] | None = None,
        key: str | os.PathLike[str] | None = None,
        server_name: str | None = None,
    ) -> Credentials:
        """Credentials with the PEM material read from files."""

        def read(p: str | os.PathLike[str] | None) -> bytes | None:
            return None if p is None else Path(p).read_bytes()

        if (cert is None) != (key is None):
            raise ValueError(
                "cert and key: give both (a client certificate needs its key) or neither"
            )
        return cls(
            token=token,
            root_certificates=read(ca),
            certificate_chain=read(cert),
            private_key=read(key),
            server_name=server_name,
        )

    @classmethod
    def from_env(cls) -> Credentials | None:
        """From `DICE_TOKEN`, `DICE_TLS_CA`, `DICE_TLS_CERT`, `DICE_TLS_KEY`; None if unset."""
        env = {
            k: os.environ.get(k) or None
            for k in ("DICE_TOKEN", "DICE_TLS_CA", "DICE_TLS_CERT", "DICE_TLS_KEY")
        }
        if not any(env.values()):
            return None
        return cls.from_files(
            token=env["DICE_TOKEN"],
            ca=env["DICE_TLS_CA"],
            cert=env["DICE_TLS_CERT"],
            key=env["DICE_TLS_KEY"],
        )


class _Details(
    collections.namedtuple(
        "_Details",
        ("method", "timeout", "metadata", "credentials", "wait_for_ready", "compression"),
    ),
    grpc.ClientCallDetails,
):
    pass


class _Bearer(
    grpc.UnaryUnaryClientInterceptor,
    grpc.UnaryStreamClientInterceptor,
    grpc.StreamUnaryClientInterceptor,
    grpc.StreamStreamClientInterceptor,
):
    """Adds the `authorization` metadata to every call."""

    def __init__(self, token: str) -> None:
        self._header = ("authorization", f"Bearer {token}")

    def _details(self, d: grpc.ClientCallDetails) -> grpc.ClientCallDetails:
        metadata = [*(d.metadata or ()), self._header]
        return _Details(
            d.method,
            d.timeout,
            metadata,
            d.credentials,
            getattr(d, "wait_for_ready", None),
            getattr(d, "compression", None),
        )

    def intercept_unary_unary(
        self, continuation: Callable[..., Any], details: Any, request: Any
    ) -> Any:
        return continuation(self._details(details), request)

    def intercept_unary_stream(
        self, continuation: Callable[..., Any], details: Any, request: Any
    ) -> Any:
        return continuation(self._details(details), request)

    def intercept_stream_unary(
        self, continuation: Callable[..., Any], details: Any, requests: Any
    ) -> Any:
        return continuation(self._details(details), requests)

    def intercept_stream_stream(
        self, continuation: Callable[..., Any], details: Any, requests: Any
    ) -> Any:
        return continuation(self._details(details), requests)


def make_channel(
    address: str,
    options: Sequence[tuple[str, Any]] = (),
    credentials: Credentials | None = None,
) -> grpc.Channel:
    """A channel to `address`: TLS when `credentials` ask for it, the token on every call."""
    opts = list(options)
    if credentials is None:
        return grpc.insecure_channel(address, options=opts)
    if credentials.uses_tls:
        if credentials.server_name:
            opts.append(("grpc.ssl_target_name_override", credentials.server_name))
        channel = grpc.secure_channel(
            address,
            grpc.ssl_channel_credentials(
                root_certificates=credentials.root_certificates,
                private_key=credentials.private_key,
                certificate_chain=credentials.certificate_chain,
            ),
            options=opts,
        )
    else:
        channel = grpc.insecure_channel(address, options=opts)
    if credentials.token:
        channel = grpc.intercept_channel(channel, _Bearer(credentials.token))
    return channel

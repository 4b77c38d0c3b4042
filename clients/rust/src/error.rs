//! The error type of the client library.

use crate::tensor::TensorError;

/// What went wrong talking to an agent or env service.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The server answered an RPC with a non-OK status.
    #[error("{rpc} failed: {code:?}: {message}", code = .status.code(), message = .status.message())]
    Status {
        /// RPC name, e.g. `Act`.
        rpc: &'static str,
        /// The status the server returned.
        status: tonic::Status,
    },
    /// The address could not be parsed into an endpoint URI.
    #[error("invalid address {addr:?}: {reason}")]
    InvalidAddress {
        /// The address as given.
        addr: String,
        /// Why it is invalid.
        reason: String,
    },
    /// Connecting to the server failed.
    #[error("cannot connect to {addr}: {reason}")]
    Transport {
        /// Endpoint URI.
        addr: String,
        /// The transport error with its causes, e.g. `tcp connect error: Connection refused`.
        reason: String,
    },
    /// A tensor in a reply (or in local input) is malformed.
    #[error("{field}: {error}")]
    Tensor {
        /// Where the tensor was, e.g. `ActResponse.chunks`.
        field: String,
        /// What is wrong with it.
        error: TensorError,
    },
    /// A reply is well-formed protobuf but breaks the service contract (a missing field, a
    /// shape that disagrees with the request or the spec).
    #[error("bad {rpc} reply: {reason}")]
    BadReply {
        /// RPC name.
        rpc: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// A local argument is invalid; nothing was sent.
    #[error("invalid argument: {0}")]
    InvalidInput(String),
}

impl ClientError {
    /// The gRPC code when the server returned a status, else `None`.
    pub fn code(&self) -> Option<tonic::Code> {
        match self {
            ClientError::Status { status, .. } => Some(status.code()),
            _ => None,
        }
    }

    /// The server's status, when there is one.
    pub fn status(&self) -> Option<&tonic::Status> {
        match self {
            ClientError::Status { status, .. } => Some(status),
            _ => None,
        }
    }

    /// Wraps a status returned by `rpc`.
    pub(crate) fn rpc(rpc: &'static str) -> impl FnOnce(tonic::Status) -> ClientError {
        move |status| ClientError::Status { rpc, status }
    }

    /// A malformed tensor at `field`.
    pub(crate) fn tensor(field: &str) -> impl FnOnce(TensorError) -> ClientError + '_ {
        move |error| ClientError::Tensor {
            field: field.to_string(),
            error,
        }
    }

    /// A contract violation in a reply of `rpc`.
    pub(crate) fn bad_reply(rpc: &'static str, reason: impl Into<String>) -> ClientError {
        ClientError::BadReply {
            rpc,
            reason: reason.into(),
        }
    }
}

/// Result alias of the client library.
pub type Result<T, E = ClientError> = std::result::Result<T, E>;

/// Turns `host:port` into `http://host:port`; keeps URIs with a scheme as they are.
pub(crate) fn endpoint_uri(addr: &str) -> Result<tonic::transport::Endpoint> {
    let addr = addr.trim();
    let uri = if addr.contains("://") {
        addr.to_string()
    } else {
        format!("http://{addr}")
    };
    tonic::transport::Endpoint::from_shared(uri).map_err(|e| ClientError::InvalidAddress {
        addr: addr.to_string(),
        reason: e.to_string(),
    })
}

/// Connects to `addr` (`host:port` or a URI) with the library's transport settings, over
/// TLS when `tls` is given (the scheme becomes `https`).
pub(crate) async fn connect_channel(
    addr: &str,
    tls: Option<&crate::client::TlsOptions>,
) -> Result<tonic::transport::Channel> {
    let mut endpoint = endpoint_uri(addr)?
        .connect_timeout(std::time::Duration::from_secs(10))
        .tcp_nodelay(true);
    if let Some(tls) = tls {
        let host = endpoint.uri().host().unwrap_or("localhost").to_string();
        let uri = format!(
            "https://{}",
            endpoint
                .uri()
                .authority()
                .map_or(addr.to_string(), |a| a.to_string())
        );
        endpoint = tonic::transport::Endpoint::from_shared(uri)
            .map_err(|e| ClientError::InvalidAddress {
                addr: addr.to_string(),
                reason: e.to_string(),
            })?
            .connect_timeout(std::time::Duration::from_secs(10))
            .tcp_nodelay(true)
            .tls_config(tls.client_config(&host))
            .map_err(|e| ClientError::Transport {
                addr: addr.to_string(),
                reason: error_chain(&e),
            })?;
    }
    endpoint
        .connect()
        .await
        .map_err(|e| ClientError::Transport {
            addr: endpoint.uri().to_string(),
            reason: error_chain(&e),
        })
}

/// `e` and its causes joined by `: `, skipping a cause that repeats the previous message
/// (hyper and tonic wrap errors several times with the same text).
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut next = Some(e);
    while let Some(err) = next {
        let text = err.to_string();
        if parts.last() != Some(&text) {
            parts.push(text);
        }
        next = err.source();
    }
    parts.join(": ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bare_host_port_gets_http_scheme() {
        let e = endpoint_uri("127.0.0.1:50051").unwrap();
        assert_eq!(e.uri().to_string(), "http://127.0.0.1:50051/");
        let e = endpoint_uri("http://localhost:7").unwrap();
        assert_eq!(e.uri().host(), Some("localhost"));
    }

    #[test]
    fn status_error_shows_rpc_code_and_message() {
        let err = ClientError::rpc("Act")(tonic::Status::invalid_argument("obs: expected [-1, 6]"));
        assert_eq!(err.code(), Some(tonic::Code::InvalidArgument));
        let text = err.to_string();
        assert!(text.starts_with("Act failed: InvalidArgument"), "{text}");
        assert!(text.contains("obs: expected [-1, 6]"), "{text}");
    }

    #[test]
    fn error_chain_skips_repeats() {
        #[derive(Debug, thiserror::Error)]
        #[error("outer")]
        struct Outer(#[source] Mid);
        #[derive(Debug, thiserror::Error)]
        #[error("outer")]
        struct Mid(#[source] std::io::Error);
        let e = Outer(Mid(std::io::Error::other("refused")));
        assert_eq!(error_chain(&e), "outer: refused");
    }

    #[test]
    fn garbage_address_is_invalid() {
        assert!(matches!(
            endpoint_uri("not a uri"),
            Err(ClientError::InvalidAddress { .. })
        ));
    }
}

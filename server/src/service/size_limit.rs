//! RESOURCE_EXHAUSTED for oversize messages. tonic refuses a message over
//! `--max-message-bytes` with OUT_OF_RANGE ("... message length too large ..."), in the
//! headers of a trailers-only reply when it is the request, in the trailers when it is the
//! reply it was encoding; gRPC's convention (and every other gRPC implementation) is
//! RESOURCE_EXHAUSTED, which is what clients check for. Both places are rewritten here.

use http::HeaderMap;
use http_body::{Body, Frame, SizeHint};
use std::pin::Pin;
use std::task::{ready, Context, Poll};

/// Sets `grpc-status` to RESOURCE_EXHAUSTED (8) where `h` carries tonic's size-limit
/// OUT_OF_RANGE (11); any other status is left alone.
fn rewrite(h: &mut HeaderMap) {
    let oversize = h.get("grpc-status").is_some_and(|v| v == "11")
        && h.get("grpc-message")
            .and_then(|m| m.to_str().ok())
            .is_some_and(|m| m.contains("length%20too%20large") || m.contains("length too large"));
    if oversize {
        h.insert("grpc-status", http::HeaderValue::from_static("8"));
    }
}

/// The response with its size-limit status rewritten, in its headers now and in its
/// trailers when they come.
pub fn size_limit_code<B>(mut resp: http::Response<B>) -> http::Response<SizeLimitBody<B>> {
    rewrite(resp.headers_mut());
    resp.map(|inner| SizeLimitBody { inner })
}

pin_project_lite::pin_project! {
    /// A response body whose trailers get [`rewrite`].
    pub struct SizeLimitBody<B> {
        #[pin]
        inner: B,
    }
}

impl<B: Body> Body for SizeLimitBody<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let frame = ready!(self.project().inner.poll_frame(cx));
        Poll::Ready(frame.map(|f| {
            f.map(|f| match f.into_trailers() {
                Ok(mut trailers) => {
                    rewrite(&mut trailers);
                    Frame::trailers(trailers)
                }
                Err(data) => data,
            })
        }))
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(status: &str, message: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert("grpc-status", status.parse().unwrap());
        h.insert("grpc-message", message.parse().unwrap());
        h
    }

    #[test]
    fn only_the_size_limit_out_of_range_becomes_resource_exhausted() {
        let mut h = headers(
            "11",
            "Error, encoded message length too large: found 9 bytes",
        );
        rewrite(&mut h);
        assert_eq!(h["grpc-status"], "8");
        let mut h = headers("11", "Error,%20decoded%20message%20length%20too%20large");
        rewrite(&mut h);
        assert_eq!(h["grpc-status"], "8");
        let mut h = headers("11", "seed out of range");
        rewrite(&mut h);
        assert_eq!(h["grpc-status"], "11");
        let mut h = headers("3", "message length too large");
        rewrite(&mut h);
        assert_eq!(h["grpc-status"], "3");
    }
}

//! Bearer-token authentication with roles, as a tower layer in front of every service.
//!
//! Each request's `authorization: Bearer <token>` header is compared, in constant time, with
//! every configured token; the matching token's role must cover the RPC's required role
//! ([`required_role`]). No token or an unknown one -> UNAUTHENTICATED; a role without the
//! right -> PERMISSION_DENIED. grpc.health.v1 stays open (load balancers and orchestrators
//! probe it without credentials). Tokens are never logged: [`Token`] redacts itself.

use serde::Deserialize;
use std::fmt;
use std::sync::Arc;
use std::task::{Context, Poll};
use tonic::Status;

/// What a token may do. Each role includes the rights of the ones before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Read server and agent info, act, push transitions.
    Actor,
    /// Also train, switch background training, upload demos, pretrain.
    Trainer,
    /// Also create, delete, load and save agents.
    Admin,
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Role::Actor => "actor",
            Role::Trainer => "trainer",
            Role::Admin => "admin",
        })
    }
}

/// A secret that never prints.
#[derive(Clone, Deserialize)]
#[serde(transparent)]
pub struct Token(String);

impl Token {
    /// Wraps a secret.
    pub fn new(secret: impl Into<String>) -> Self {
        Self(secret.into())
    }

    /// The secret's bytes.
    pub fn expose(&self) -> &[u8] {
        self.0.as_bytes()
    }
}

impl fmt::Debug for Token {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Token(<redacted>)")
    }
}

/// One configured client identity.
#[derive(Debug, Clone)]
pub struct Principal {
    /// Name for logs and errors (never the token).
    pub name: String,
    /// Its role.
    pub role: Role,
    /// Its secret.
    pub token: Token,
}

/// The role an RPC needs; `None`: open to everyone (health checks).
pub fn required_role(path: &str) -> Option<Role> {
    let (service, method) = path.trim_start_matches('/').split_once('/')?;
    match service {
        "grpc.health.v1.Health" => None,
        "dice.v1.Agent" => Some(match method {
            "GetServerInfo" | "ListAgents" | "DescribeAgent" | "GetStats" | "ListCheckpoints"
            | "Act" | "ActStream" | "PushTransitions" => Role::Actor,
            "Train" | "SetBackgroundTraining" | "UploadDemos" | "Pretrain" | "SelectPrior" => {
                Role::Trainer
            }
            // CreateAgent, DeleteAgent, LoadCheckpoint, SaveCheckpoint and any RPC added
            // later without a decision here: the safe default.
            _ => Role::Admin,
        }),
        // Reflection, the Env service and anything else: any valid token.
        _ => Some(Role::Actor),
    }
}

/// Compares two byte strings in time that depends only on their lengths.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The configured principals.
#[derive(Debug, Clone, Default)]
pub struct Auth {
    principals: Vec<Principal>,
}

impl Auth {
    /// Auth over `principals`; an empty list turns authentication off.
    pub fn new(principals: Vec<Principal>) -> Self {
        Self { principals }
    }

    /// Whether any token is configured.
    pub fn enabled(&self) -> bool {
        !self.principals.is_empty()
    }

    /// The principal whose token is `presented`. Every token is compared (no early exit),
    /// so the time taken does not reveal which one matched or how much of one did.
    fn identify(&self, presented: &[u8]) -> Option<&Principal> {
        let mut found = None;
        for p in &self.principals {
            if constant_time_eq(p.token.expose(), presented) {
                found = Some(p);
            }
        }
        found
    }

    /// Checks the `authorization` header against the role `path` needs.
    pub fn check(&self, path: &str, headers: &http::HeaderMap) -> Result<(), Status> {
        if !self.enabled() {
            return Ok(());
        }
        let Some(need) = required_role(path) else {
            return Ok(());
        };
        let header = headers
            .get(http::header::AUTHORIZATION)
            .ok_or_else(|| {
                Status::unauthenticated(
                    "missing `authorization` metadata: expected `Bearer <token>`",
                )
            })?
            .as_bytes();
        let presented = header
            .strip_prefix(b"Bearer ")
            .or_else(|| header.strip_prefix(b"bearer "))
            .ok_or_else(|| {
                Status::unauthenticated(
                    "malformed `authorization` metadata: expected `Bearer <token>`",
                )
            })?;
        let who = self
            .identify(presented)
            .ok_or_else(|| Status::unauthenticated("unknown bearer token"))?;
        if who.role >= need {
            Ok(())
        } else {
            let method = path.rsplit('/').next().unwrap_or(path);
            Err(Status::permission_denied(format!(
                "{method} needs role `{need}` or above; token `{}` has role `{}`",
                who.name, who.role
            )))
        }
    }
}

/// Tower layer running [`Auth::check`] before the wrapped service.
#[derive(Debug, Clone)]
pub struct AuthLayer {
    auth: Arc<Auth>,
}

impl AuthLayer {
    /// A layer over `auth`.
    pub fn new(auth: Arc<Auth>) -> Self {
        Self { auth }
    }
}

impl<S> tower::Layer<S> for AuthLayer {
    type Service = AuthService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        AuthService {
            inner,
            auth: self.auth.clone(),
        }
    }
}

/// The service [`AuthLayer`] makes.
#[derive(Debug, Clone)]
pub struct AuthService<S> {
    inner: S,
    auth: Arc<Auth>,
}

impl<S, B, R> tower::Service<http::Request<B>> for AuthService<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<R>>,
    R: Default,
{
    type Response = http::Response<R>;
    type Error = S::Error;
    type Future = futures::future::Either<
        futures::future::Ready<Result<http::Response<R>, S::Error>>,
        S::Future,
    >;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        match self.auth.check(req.uri().path(), req.headers()) {
            Ok(()) => futures::future::Either::Right(self.inner.call(req)),
            Err(status) => {
                futures::future::Either::Left(futures::future::ready(Ok(status.into_http())))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn auth() -> Auth {
        let p = |name: &str, role, token: &str| Principal {
            name: name.into(),
            role,
            token: Token::new(token),
        };
        Auth::new(vec![
            p("sim", Role::Actor, "tok-actor"),
            p("learner", Role::Trainer, "tok-trainer"),
            p("ops", Role::Admin, "tok-admin"),
        ])
    }

    fn headers(value: &str) -> http::HeaderMap {
        let mut h = http::HeaderMap::new();
        h.insert(http::header::AUTHORIZATION, value.parse().unwrap());
        h
    }

    #[test]
    fn roles_nest_and_map_onto_codes() {
        let a = auth();
        let act = "/dice.v1.Agent/Act";
        let train = "/dice.v1.Agent/Train";
        let create = "/dice.v1.Agent/CreateAgent";
        assert!(a.check(act, &headers("Bearer tok-actor")).is_ok());
        assert_eq!(
            a.check(train, &headers("Bearer tok-actor"))
                .unwrap_err()
                .code(),
            tonic::Code::PermissionDenied
        );
        assert!(a.check(train, &headers("Bearer tok-trainer")).is_ok());
        assert_eq!(
            a.check(create, &headers("Bearer tok-trainer"))
                .unwrap_err()
                .code(),
            tonic::Code::PermissionDenied
        );
        assert!(a.check(create, &headers("Bearer tok-admin")).is_ok());
        for bad in [
            "Bearer tok-actorX",
            "Bearer tok-acto",
            "Basic tok-admin",
            "tok-admin",
        ] {
            assert_eq!(
                a.check(act, &headers(bad)).unwrap_err().code(),
                tonic::Code::Unauthenticated,
                "{bad}"
            );
        }
        let none = a.check(act, &http::HeaderMap::new()).unwrap_err();
        assert_eq!(none.code(), tonic::Code::Unauthenticated);
        assert!(a
            .check("/grpc.health.v1.Health/Check", &http::HeaderMap::new())
            .is_ok());
        assert_eq!(
            required_role("/dice.v1.Agent/SomethingNew"),
            Some(Role::Admin)
        );
        assert!(Auth::default()
            .check(create, &http::HeaderMap::new())
            .is_ok());
    }

    #[test]
    fn errors_and_debug_never_show_a_token() {
        let a = auth();
        let e = a
            .check("/dice.v1.Agent/DeleteAgent", &headers("Bearer tok-actor"))
            .unwrap_err();
        assert!(!e.message().contains("tok-"), "{}", e.message());
        assert!(e.message().contains("`sim`") && e.message().contains("admin"));
        assert!(!format!("{a:?}").contains("tok-"));
    }
}

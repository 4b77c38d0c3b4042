//! `dice serve --config server.toml`: who may call (tokens and roles), TLS, limits,
//! durability and shutdown. Every field has a default, so an empty file (or none) serves
//! on plaintext loopback without auth, as before.
//!
//! ```toml
//! [[auth.tokens]]
//! name = "sim-1"            # shown in errors and logs instead of the token
//! role = "actor"            # actor | trainer | admin
//! token_env = "DICE_SIM_TOKEN"   # or token_file = "..." or token = "..."
//!
//! [tls]
//! cert = "server.pem"
//! key = "server.key"
//! client_ca = "ca.pem"      # optional: require client certificates signed by this CA
//!
//! [limits]
//! max_rows_per_request = 1024
//! max_concurrent_requests = 256   # per agent
//! max_queued_rows = 4096          # per agent, waiting in the act batcher
//!
//! [durability]
//! enabled = true
//! fsync = "always"          # always | interval | never
//! snapshot_every_s = 300
//! ```

use super::auth::{Auth, Principal, Role, Token};
use crate::error::{DiceError, Result};
pub use crate::host::durable::{DurabilitySettings, FsyncPolicy};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// The whole file.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerSettings {
    /// Tokens and roles.
    pub auth: AuthSettings,
    /// TLS; off unless `cert` and `key` are set.
    pub tls: TlsSettings,
    /// Request and queue limits.
    pub limits: LimitSettings,
    /// Write-ahead log and snapshots.
    pub durability: DurabilitySettings,
    /// SIGTERM handling.
    pub shutdown: ShutdownSettings,
}

/// `[auth]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AuthSettings {
    /// Each client identity; none turns authentication off.
    pub tokens: Vec<TokenSettings>,
}

/// One `[[auth.tokens]]` entry: the secret comes from exactly one of `token`, `token_file`
/// or `token_env`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TokenSettings {
    /// Name shown in errors (never the token).
    pub name: String,
    /// Role.
    pub role: Role,
    /// The secret inline.
    pub token: Option<Token>,
    /// A file whose content (trimmed) is the secret.
    pub token_file: Option<PathBuf>,
    /// An environment variable holding the secret.
    pub token_env: Option<String>,
}

/// `[tls]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TlsSettings {
    /// PEM certificate chain of the server.
    pub cert: Option<PathBuf>,
    /// PEM private key of the server.
    pub key: Option<PathBuf>,
    /// PEM CA: when set, clients must present a certificate it signed.
    pub client_ca: Option<PathBuf>,
}

/// `[limits]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LimitSettings {
    /// Largest message accepted and sent, bytes.
    pub max_message_bytes: usize,
    /// Most observation rows in one Act request, or steps in one push.
    pub max_rows_per_request: usize,
    /// Most requests in flight per agent (Act, ActStream messages, pushes, trains).
    pub max_concurrent_requests: usize,
    /// Most observation rows waiting in one agent's act batcher.
    pub max_queued_rows: usize,
    /// Most agents on the server.
    pub max_agents: usize,
    /// Most steps one agent holds in unfinished episodes (a replay quota).
    pub max_staged_steps: usize,
}

impl Default for LimitSettings {
    fn default() -> Self {
        Self {
            max_message_bytes: super::DEFAULT_MAX_MESSAGE_BYTES,
            max_rows_per_request: 4096,
            max_concurrent_requests: 512,
            max_queued_rows: 16_384,
            max_agents: 64,
            max_staged_steps: 1_000_000,
        }
    }
}

/// `[shutdown]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ShutdownSettings {
    /// Longest wait for in-flight requests after SIGTERM, seconds.
    pub drain_timeout_s: u64,
}

impl Default for ShutdownSettings {
    fn default() -> Self {
        Self {
            drain_timeout_s: 30,
        }
    }
}

impl ServerSettings {
    /// Reads and checks a settings file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| DiceError::io(path, e))?;
        let s: Self = toml::from_str(&text).map_err(|e| {
            DiceError::invalid(path.display().to_string(), "valid server settings TOML", e)
        })?;
        s.validate()?;
        Ok(s)
    }

    /// Cross-field checks, naming the field.
    pub fn validate(&self) -> Result<()> {
        let l = &self.limits;
        for (field, v) in [
            ("limits.max_message_bytes", l.max_message_bytes),
            ("limits.max_rows_per_request", l.max_rows_per_request),
            ("limits.max_concurrent_requests", l.max_concurrent_requests),
            ("limits.max_queued_rows", l.max_queued_rows),
            ("limits.max_agents", l.max_agents),
            ("limits.max_staged_steps", l.max_staged_steps),
            ("durability.keep_snapshots", self.durability.keep_snapshots),
        ] {
            if v == 0 {
                return Err(DiceError::invalid(field, "a positive integer", 0));
            }
        }
        if self.durability.segment_bytes < 4096 {
            return Err(DiceError::invalid(
                "durability.segment_bytes",
                "at least 4096",
                self.durability.segment_bytes,
            ));
        }
        match (&self.tls.cert, &self.tls.key) {
            (Some(_), None) => {
                return Err(DiceError::invalid(
                    "tls.key",
                    "a PEM key path (tls.cert is set)",
                    "nothing",
                ))
            }
            (None, Some(_)) => {
                return Err(DiceError::invalid(
                    "tls.cert",
                    "a PEM certificate path (tls.key is set)",
                    "nothing",
                ))
            }
            (None, None) if self.tls.client_ca.is_some() => {
                return Err(DiceError::invalid(
                    "tls.client_ca",
                    "nothing without tls.cert and tls.key",
                    "a path",
                ))
            }
            _ => {}
        }
        let mut names = std::collections::BTreeSet::new();
        for (i, t) in self.auth.tokens.iter().enumerate() {
            if !names.insert(&t.name) {
                return Err(DiceError::invalid(
                    format!("auth.tokens[{i}].name"),
                    "a name not used by another token",
                    &t.name,
                ));
            }
            let sources = [
                t.token.is_some(),
                t.token_file.is_some(),
                t.token_env.is_some(),
            ];
            if sources.iter().filter(|s| **s).count() != 1 {
                return Err(DiceError::invalid(
                    format!("auth.tokens[{i}] ({})", t.name),
                    "exactly one of token, token_file, token_env",
                    format!("{} of them", sources.iter().filter(|s| **s).count()),
                ));
            }
        }
        Ok(())
    }

    /// Resolves every token (reading files and environment variables) into an [`Auth`].
    pub fn auth(&self) -> Result<Auth> {
        let mut principals = Vec::new();
        for (i, t) in self.auth.tokens.iter().enumerate() {
            let field = format!("auth.tokens[{i}] ({})", t.name);
            let secret = if let Some(tok) = &t.token {
                tok.clone()
            } else if let Some(path) = &t.token_file {
                let text = std::fs::read_to_string(path).map_err(|e| DiceError::io(path, e))?;
                Token::new(text.trim())
            } else if let Some(var) = &t.token_env {
                Token::new(std::env::var(var).map_err(|_| {
                    DiceError::invalid(
                        &field,
                        format!("environment variable {var} to be set"),
                        "unset",
                    )
                })?)
            } else {
                unreachable!("validate() checked there is exactly one token source")
            };
            if secret.expose().len() < 16 {
                return Err(DiceError::invalid(
                    field,
                    "a token of at least 16 bytes",
                    format!("{} bytes", secret.expose().len()),
                ));
            }
            principals.push(Principal {
                name: t.name.clone(),
                role: t.role,
                token: secret,
            });
        }
        Ok(Auth::new(principals))
    }

    /// The tonic TLS config, when TLS is on.
    pub fn tls_config(&self) -> Result<Option<tonic::transport::ServerTlsConfig>> {
        let (Some(cert), Some(key)) = (&self.tls.cert, &self.tls.key) else {
            return Ok(None);
        };
        let read = |p: &PathBuf| std::fs::read(p).map_err(|e| DiceError::io(p, e));
        let identity = tonic::transport::Identity::from_pem(read(cert)?, read(key)?);
        let mut tls = tonic::transport::ServerTlsConfig::new().identity(identity);
        if let Some(ca) = &self.tls.client_ca {
            tls = tls.client_ca_root(tonic::transport::Certificate::from_pem(read(ca)?));
        }
        Ok(Some(tls))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_parse_and_bad_fields_are_named() {
        let s: ServerSettings = toml::from_str("").unwrap();
        s.validate().unwrap();
        assert!(!s.auth().unwrap().enabled());
        let s: ServerSettings = toml::from_str(
            "[[auth.tokens]]\nname = \"a\"\nrole = \"actor\"\ntoken = \"0123456789abcdef\"\n\
             token_env = \"X\"\n",
        )
        .unwrap();
        let e = s.validate().unwrap_err().to_string();
        assert!(
            e.contains("auth.tokens[0] (a)") && e.contains("exactly one"),
            "{e}"
        );
        let s: ServerSettings =
            toml::from_str("[[auth.tokens]]\nname = \"a\"\nrole = \"admin\"\ntoken = \"short\"\n")
                .unwrap();
        let e = s.auth().unwrap_err().to_string();
        assert!(
            e.contains("at least 16 bytes") && !e.contains("short"),
            "{e}"
        );
        assert!(toml::from_str::<ServerSettings>("[limits]\nmax_rowz = 1\n").is_err());
        let s: ServerSettings = toml::from_str("[tls]\ncert = \"c.pem\"\n").unwrap();
        assert!(s.validate().unwrap_err().to_string().contains("tls.key"));
    }
}

//! Auth and TLS against the real `dice serve`: every RPC under every role, and TLS with
//! certificates these tests make themselves (rcgen), with and without trust.

mod common;

use common::{spawn_service, Scratch, Service};
use dice_client::pb::{self, agent_client::AgentClient as Raw};
use dice_client::{AgentClient, AuthChannel, Bearer, ConnectOptions, TlsOptions};
use std::path::Path;
use tonic::Code;

const ACTOR: &str = "actor-token-0123456789";
const TRAINER: &str = "trainer-token-0123456789";
const ADMIN: &str = "admin-token-0123456789";

/// The three tokens, one from each source (inline, environment, file).
fn tokens_toml(dir: &Path) -> String {
    let file = dir.join("admin.token");
    std::fs::write(&file, format!("{ADMIN}\n")).expect("write token file");
    format!(
        "[[auth.tokens]]\nname = \"sim\"\nrole = \"actor\"\ntoken = \"{ACTOR}\"\n\n\
         [[auth.tokens]]\nname = \"learner\"\nrole = \"trainer\"\ntoken_env = \"DICE_TEST_TRAINER\"\n\n\
         [[auth.tokens]]\nname = \"ops\"\nrole = \"admin\"\ntoken_file = {file:?}\n"
    )
}

/// `[tls]` with the server certificate and key written into `dir`, and optionally the
/// client CA.
fn tls_toml(dir: &Path, pki: &Pki, client_ca: bool) -> String {
    let (cert, key, ca) = (
        dir.join("server.pem"),
        dir.join("server.key"),
        dir.join("ca.pem"),
    );
    std::fs::write(&cert, &pki.server.0).unwrap();
    std::fs::write(&key, &pki.server.1).unwrap();
    std::fs::write(&ca, &pki.ca).unwrap();
    let mut t = format!("[tls]\ncert = {cert:?}\nkey = {key:?}\n");
    if client_ca {
        t += &format!("client_ca = {ca:?}\n");
    }
    t
}

/// `dice serve --config <dir>/server.toml`.
fn serve_with(dir: &Path, config: &str) -> Service {
    std::fs::write(dir.join("server.toml"), config).expect("write config");
    std::env::set_var("DICE_TEST_TRAINER", TRAINER);
    let data = dir.join("data");
    let config = dir.join("server.toml");
    let args = [
        "serve",
        "--addr",
        "127.0.0.1:0",
        "--data-dir",
        data.to_str().expect("utf-8 path"),
        "--config",
        config.to_str().expect("utf-8 path"),
    ];
    spawn_service(&args, &dir.join("serve.log"))
}

async fn raw(addr: &str, token: Option<&str>) -> Raw<AuthChannel> {
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .expect("uri")
        .connect()
        .await
        .expect("connect");
    Raw::with_interceptor(channel, Bearer::new(token).expect("token"))
}

/// The server's overall health, asked in plaintext without a token.
async fn health_without_token(
    addr: &str,
) -> Result<tonic_health::pb::HealthCheckResponse, tonic::Status> {
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .expect("uri")
        .connect()
        .await
        .expect("connect");
    tonic_health::pb::health_client::HealthClient::new(channel)
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .map(tonic::Response::into_inner)
}

fn code<T>(r: Result<tonic::Response<T>, tonic::Status>) -> Code {
    r.map_or_else(|s| s.code(), |_| Code::Ok)
}

/// Every Agent RPC with the role the issue assigns it.
const RPCS: [(&str, u8); 17] = [
    ("GetServerInfo", 0),
    ("ListAgents", 0),
    ("DescribeAgent", 0),
    ("GetStats", 0),
    ("ListCheckpoints", 0),
    ("Act", 0),
    ("ActStream", 0),
    ("PushTransitions", 0),
    ("Train", 1),
    ("SetBackgroundTraining", 1),
    ("UploadDemos", 1),
    ("Pretrain", 1),
    ("SelectPrior", 1),
    ("CreateAgent", 2),
    ("DeleteAgent", 2),
    ("LoadCheckpoint", 2),
    ("SaveCheckpoint", 2),
];

/// Calls `rpc` on a missing agent: an admitted call fails with NOT_FOUND or
/// INVALID_ARGUMENT (or succeeds), a refused one with UNAUTHENTICATED / PERMISSION_DENIED.
async fn call(c: &mut Raw<AuthChannel>, rpc: &str) -> Code {
    let id = || "no-such-agent".to_string();
    let r = || pb::AgentRef { agent_id: id() };
    match rpc {
        "GetServerInfo" => code(c.get_server_info(pb::GetServerInfoRequest {}).await),
        "ListAgents" => code(c.list_agents(pb::ListAgentsRequest {}).await),
        "DescribeAgent" => code(c.describe_agent(r()).await),
        "GetStats" => code(c.get_stats(r()).await),
        "ListCheckpoints" => code(c.list_checkpoints(pb::ListCheckpointsRequest {}).await),
        "Act" => code(
            c.act(pb::ActRequest {
                agent_id: id(),
                ..Default::default()
            })
            .await,
        ),
        "ActStream" => {
            let msgs = tokio_stream::iter(vec![pb::ActRequest {
                agent_id: id(),
                ..Default::default()
            }]);
            code(c.act_stream(msgs).await)
        }
        "PushTransitions" => code(
            c.push_transitions(pb::PushTransitionsRequest {
                agent_id: id(),
                ..Default::default()
            })
            .await,
        ),
        "Train" => code(
            c.train(pb::TrainRequest {
                agent_id: id(),
                steps: 1,
            })
            .await,
        ),
        "SetBackgroundTraining" => code(
            c.set_background_training(pb::SetBackgroundTrainingRequest {
                agent_id: id(),
                enabled: true,
            })
            .await,
        ),
        "UploadDemos" => {
            let msgs = tokio_stream::iter(vec![pb::UploadDemosRequest {
                agent_id: id(),
                ..Default::default()
            }]);
            code(c.upload_demos(msgs).await)
        }
        "Pretrain" => code(
            c.pretrain(pb::PretrainRequest {
                agent_id: id(),
                ..Default::default()
            })
            .await,
        ),
        "SelectPrior" => code(
            c.select_prior(pb::SelectPriorRequest {
                agent_id: id(),
                step: 1,
            })
            .await,
        ),
        "CreateAgent" => code(
            c.create_agent(pb::CreateAgentRequest {
                preset: "no-such-preset".into(),
                ..Default::default()
            })
            .await,
        ),
        "DeleteAgent" => code(c.delete_agent(r()).await),
        "LoadCheckpoint" => code(
            c.load_checkpoint(pb::LoadCheckpointRequest {
                agent_id: id(),
                name: "none".into(),
            })
            .await,
        ),
        "SaveCheckpoint" => code(
            c.save_checkpoint(pb::SaveCheckpointRequest {
                agent_id: id(),
                name: "none".into(),
            })
            .await,
        ),
        other => panic!("unknown rpc {other}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_rpc_checks_the_token_and_its_role() {
    let dir = Scratch::new("auth");
    let server = serve_with(&dir.0, &tokens_toml(&dir.0));
    let mut none = raw(server.addr(), None).await;
    let mut wrong = raw(server.addr(), Some("not-a-token-0123456789")).await;
    let mut by_role = [
        raw(server.addr(), Some(ACTOR)).await,
        raw(server.addr(), Some(TRAINER)).await,
        raw(server.addr(), Some(ADMIN)).await,
    ];
    for (rpc, need) in RPCS {
        assert_eq!(
            call(&mut none, rpc).await,
            Code::Unauthenticated,
            "{rpc} without a token"
        );
        assert_eq!(
            call(&mut wrong, rpc).await,
            Code::Unauthenticated,
            "{rpc} with a wrong token"
        );
        for (role, client) in by_role.iter_mut().enumerate() {
            let got = call(client, rpc).await;
            if (role as u8) < need {
                assert_eq!(got, Code::PermissionDenied, "{rpc} as role {role}");
            } else {
                assert!(
                    !matches!(got, Code::PermissionDenied | Code::Unauthenticated),
                    "{rpc} as role {role}: {got:?}"
                );
            }
        }
    }
    // Health stays open for probes; errors never echo a token.
    let health = health_without_token(server.addr())
        .await
        .expect("health without a token");
    assert_eq!(
        health.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    let denied = by_role[0]
        .delete_agent(pb::AgentRef {
            agent_id: "x".into(),
        })
        .await
        .unwrap_err();
    assert!(denied.message().contains("`sim`"), "{}", denied.message());
    assert!(!denied.message().contains(ACTOR));
    let log = std::fs::read_to_string(dir.0.join("serve.log")).unwrap_or_default();
    for t in [ACTOR, TRAINER, ADMIN] {
        assert!(!log.contains(t), "the server log shows a token");
    }
    // The typed client takes a token too.
    let typed = AgentClient::connect_with(
        server.addr(),
        &ConnectOptions {
            token: Some(ADMIN.into()),
            tls: None,
        },
    )
    .await
    .expect("connect with the admin token");
    assert!(typed.list_agents().await.expect("list").is_empty());
    assert!(AgentClient::connect(server.addr()).await.is_err());
}

/// A CA and, signed by it, a server certificate for localhost/127.0.0.1 and a client one.
struct Pki {
    ca: String,
    server: (String, String),
    client: (String, String),
}

fn make_pki(name: &str) -> Pki {
    use rcgen::{
        BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer,
        KeyPair, KeyUsagePurpose,
    };
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name
        .push(DnType::CommonName, format!("{name} test CA"));
    ca.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    let ca_key = KeyPair::generate().unwrap();
    let ca_cert = ca.self_signed(&ca_key).unwrap();
    let issuer = Issuer::new(ca, ca_key);
    let leaf = |sans: Vec<String>, usage| {
        let mut p = CertificateParams::new(sans).unwrap();
        p.distinguished_name
            .push(DnType::CommonName, "dice test leaf");
        p.extended_key_usages = vec![usage];
        let key = KeyPair::generate().unwrap();
        let cert = p.signed_by(&key, &issuer).unwrap();
        (cert.pem(), key.serialize_pem())
    };
    Pki {
        ca: ca_cert.pem(),
        server: leaf(
            vec!["localhost".into(), "127.0.0.1".into()],
            ExtendedKeyUsagePurpose::ServerAuth,
        ),
        client: leaf(
            vec!["dice-client".into()],
            ExtendedKeyUsagePurpose::ClientAuth,
        ),
    }
}

fn tls_opts(ca: Option<&str>, identity: Option<&(String, String)>) -> ConnectOptions {
    ConnectOptions {
        token: None,
        tls: Some(TlsOptions {
            ca_pem: ca.map(|c| c.as_bytes().to_vec()),
            identity_pem: identity.map(|(c, k)| (c.as_bytes().to_vec(), k.as_bytes().to_vec())),
            domain: Some("localhost".into()),
        }),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_connects_with_trust_and_refuses_without() {
    let dir = Scratch::new("tls");
    let pki = make_pki("dice");
    let other = make_pki("other");
    let server = serve_with(&dir.0, &tls_toml(&dir.0, &pki, false));
    let ok = AgentClient::connect_with(server.addr(), &tls_opts(Some(&pki.ca), None))
        .await
        .expect("TLS with the right CA");
    assert!(ok.list_agents().await.unwrap().is_empty());
    for (what, opts) in [
        ("no trusted CA", tls_opts(None, None)),
        ("another CA", tls_opts(Some(&other.ca), None)),
        ("plaintext", ConnectOptions::default()),
    ] {
        assert!(
            AgentClient::connect_with(server.addr(), &opts)
                .await
                .is_err(),
            "{what} must not connect"
        );
    }
    drop(server);

    // Client certificates required: only a client with one signed by the CA gets in.
    let dir = Scratch::new("mtls");
    let config = format!("{}\n{}", tls_toml(&dir.0, &pki, true), tokens_toml(&dir.0));
    let server = serve_with(&dir.0, &config);
    let mut with_cert = tls_opts(Some(&pki.ca), Some(&pki.client));
    assert!(
        AgentClient::connect_with(server.addr(), &with_cert)
            .await
            .is_err(),
        "auth still applies over TLS"
    );
    with_cert.token = Some(ACTOR.into());
    let c = AgentClient::connect_with(server.addr(), &with_cert)
        .await
        .expect("mutual TLS with a token");
    assert!(c.list_agents().await.unwrap().is_empty());
    for (what, mut opts) in [
        ("no client certificate", tls_opts(Some(&pki.ca), None)),
        (
            "a client certificate of another CA",
            tls_opts(Some(&pki.ca), Some(&other.client)),
        ),
    ] {
        opts.token = Some(ACTOR.into());
        assert!(
            AgentClient::connect_with(server.addr(), &opts)
                .await
                .is_err(),
            "{what} must not connect"
        );
    }
}

/// `dice serve-env --task builtin --config <dir>/env.toml`.
fn serve_env_with(dir: &Path, config: &str) -> Service {
    let path = dir.join("env.toml");
    std::fs::write(&path, config).expect("write config");
    std::env::set_var("DICE_TEST_TRAINER", TRAINER);
    let args = [
        "serve-env",
        "--task",
        "builtin",
        "--addr",
        "127.0.0.1:0",
        "--config",
        path.to_str().expect("utf-8 path"),
    ];
    spawn_service(&args, &dir.join("serve-env.log"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_env_service_takes_the_same_tokens_and_tls() {
    use dice_client::RemoteEnv;
    let dir = Scratch::new("env-auth");
    let server = serve_env_with(&dir.0, &tokens_toml(&dir.0));
    let err = RemoteEnv::connect(server.addr())
        .await
        .expect_err("no token must not connect");
    let msg = format!("{err:#}").to_lowercase();
    assert!(
        msg.contains("unauthenticated") || msg.contains("token"),
        "{msg}"
    );
    let wrong = ConnectOptions {
        token: Some("not-a-token-0123456789".into()),
        tls: None,
    };
    assert!(RemoteEnv::connect_with(server.addr(), &wrong)
        .await
        .is_err());
    // Any valid token may step an env, the actor's included.
    let actor = ConnectOptions {
        token: Some(ACTOR.into()),
        tls: None,
    };
    let env = RemoteEnv::connect_with(server.addr(), &actor)
        .await
        .expect("an actor token connects");
    assert_eq!(env.reset(Some(1)).await.expect("reset").len(), 6);
    // Health stays open for probes.
    let health = health_without_token(server.addr()).await;
    assert!(health.is_ok(), "{health:?}");
    drop(server);

    let dir = Scratch::new("env-tls");
    let pki = make_pki("env");
    let server = serve_env_with(&dir.0, &tls_toml(&dir.0, &pki, false));
    let env = RemoteEnv::connect_with(server.addr(), &tls_opts(Some(&pki.ca), None))
        .await
        .expect("TLS with the right CA");
    assert_eq!(env.spec().obs_dim, 6);
    for (what, opts) in [
        ("plaintext", ConnectOptions::default()),
        ("no trusted CA", tls_opts(None, None)),
    ] {
        assert!(
            RemoteEnv::connect_with(server.addr(), &opts).await.is_err(),
            "{what} must not connect"
        );
    }
}

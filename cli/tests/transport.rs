//! The transport of `dice serve` against the real binary over loopback: grpc.health.v1,
//! reflection, the advertised message size limit (and its status code), graceful shutdown.

use dice_client::pb;
use dice_client::ServiceProcess;
use std::process::{Command, Stdio};
use std::time::Duration;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
use tonic_reflection::pb::v1::ServerReflectionRequest;

/// `dice serve` on a free port in a scratch data folder; killed on drop.
struct Server {
    process: ServiceProcess,
    addr: String,
    _dir: tempdir::Dir,
}

mod tempdir {
    /// A folder removed on drop.
    pub struct Dir(pub std::path::PathBuf);
    impl Drop for Dir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

impl Server {
    fn start(max_message_bytes: usize) -> Self {
        static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("dice-transport-{}-{n}", std::process::id()));
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_dice"));
        cmd.args([
            "--threads",
            "1",
            "serve",
            "--addr",
            "127.0.0.1:0",
            "--data-dir",
        ])
        .arg(&dir)
        .args(["--max-message-bytes", &max_message_bytes.to_string()])
        .stderr(Stdio::null());
        let process = ServiceProcess::spawn(cmd, Duration::from_secs(120)).expect("dice serve");
        Self {
            addr: process.endpoint(),
            process,
            _dir: tempdir::Dir(dir),
        }
    }
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("a tokio runtime")
}

#[test]
fn serve_reports_health_and_lists_its_services_by_reflection() {
    let server = Server::start(1 << 20);
    runtime().block_on(async {
        let channel = tonic::transport::Channel::from_shared(server.addr.clone())
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut health = HealthClient::new(channel.clone());
        let req = tonic_health::pb::HealthCheckRequest {
            service: "dice.v1.Agent".into(),
        };
        let status = health.check(req).await.unwrap().into_inner().status;
        assert_eq!(status, ServingStatus::Serving as i32);

        let mut refl = ServerReflectionClient::new(channel);
        let req = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut replies = refl
            .server_reflection_info(tokio_stream::iter([req]))
            .await
            .unwrap()
            .into_inner();
        let reply = replies.message().await.unwrap().expect("one reply");
        let Some(MessageResponse::ListServicesResponse(list)) = reply.message_response else {
            panic!("expected a service list, got {:?}", reply.message_response);
        };
        let mut names: Vec<_> = list.service.iter().map(|s| s.name.as_str()).collect();
        names.sort_unstable();
        // Exactly what is served: not the Env service, whose descriptor is compiled in too.
        assert_eq!(
            names,
            [
                "dice.v1.Agent",
                "grpc.health.v1.Health",
                "grpc.reflection.v1.ServerReflection",
                "grpc.reflection.v1alpha.ServerReflection"
            ]
        );
    });
}

#[test]
fn oversize_messages_are_refused_with_resource_exhausted_and_the_limit_is_advertised() {
    let limit = 64 << 10;
    let server = Server::start(limit);
    runtime().block_on(async {
        let mut client = pb::agent_client::AgentClient::connect(server.addr.clone())
            .await
            .unwrap()
            .max_encoding_message_size(usize::MAX);
        let info = client
            .get_server_info(pb::GetServerInfoRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!(info.max_message_bytes, limit as u64);
        let rows = limit / 24 + 1;
        let req =
            dice_client::act_request("any", &vec![0.0; rows * 6], 6, pb::ActMode::BestOfN, None);
        let err = client.act(req).await.unwrap_err();
        assert_eq!(err.code(), tonic::Code::ResourceExhausted, "{err:?}");
        assert!(err.message().contains("too large"), "{}", err.message());
        // The server keeps serving.
        assert!(client.list_agents(pb::ListAgentsRequest {}).await.is_ok());
    });
}

#[cfg(unix)]
#[test]
fn sigterm_stops_the_server_cleanly() {
    let mut server = Server::start(1 << 20);
    let pid = server.process.id().to_string();
    let killed = Command::new("kill").args(["-TERM", &pid]).status().unwrap();
    assert!(killed.success());
    let status = server.process.wait().unwrap();
    assert!(status.success(), "exit status {status:?}");
}

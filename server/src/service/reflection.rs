//! gRPC server reflection, `grpc.reflection.v1` and `v1alpha` (which most tools still
//! speak), for exactly the services a server hosts.
//!
//! Differences from `tonic_reflection`'s server, which this replaces: `ListServices`
//! names only what is served (`dice serve` does not list `dice.v1.Env`); a file comes with
//! its transitive dependencies (the requested file first, as the C++ and Go servers do),
//! so a client building messages from reflection alone resolves `dice.v1.Tensor`; only
//! files reachable from the served services are known; a failed lookup is an
//! `ErrorResponse` on the stream, which stays open, as the protocol asks.

use prost::Message;
use prost_types::{DescriptorProto, FileDescriptorProto, FileDescriptorSet};
use std::collections::{HashMap, HashSet};
use std::pin::Pin;
use std::sync::Arc;
use tokio_stream::{Stream, StreamExt};
use tonic::{Code, Request, Response, Status, Streaming};
use tonic_reflection::pb::v1 as r1;
use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
use tonic_reflection::pb::v1alpha as r1a;

/// The descriptors behind the served services.
#[derive(Debug, Default)]
pub struct Index {
    services: Vec<String>,
    /// File name -> (encoded `FileDescriptorProto`, names of its dependencies).
    files: HashMap<String, (Vec<u8>, Vec<String>)>,
    /// Fully qualified symbol (message, enum, service, method) -> its file.
    symbols: HashMap<String, String>,
    messages: HashSet<String>,
}

impl Index {
    /// The index of `services` (fully qualified names, e.g. `dice.v1.Agent`), which must
    /// be declared in `sets` (encoded `FileDescriptorSet`s); the files they need come
    /// along, every other file is left out.
    pub fn new(services: &[&str], sets: &[&[u8]]) -> anyhow::Result<Self> {
        let mut all: HashMap<String, FileDescriptorProto> = HashMap::new();
        for set in sets {
            for f in FileDescriptorSet::decode(*set)?.file {
                all.entry(f.name().to_string()).or_insert(f);
            }
        }
        let mut index = Self {
            services: services.iter().map(|s| s.to_string()).collect(),
            ..Self::default()
        };
        let mut todo: Vec<String> = Vec::new();
        for &svc in services {
            let file = all.values().find(|f| {
                f.service
                    .iter()
                    .any(|s| qualified(f.package(), s.name()) == svc)
            });
            let file = file.ok_or_else(|| anyhow::anyhow!("no descriptor declares {svc}"))?;
            todo.push(file.name().to_string());
        }
        while let Some(name) = todo.pop() {
            if index.files.contains_key(&name) {
                continue;
            }
            let f = all
                .get(&name)
                .ok_or_else(|| anyhow::anyhow!("descriptor {name} is missing"))?;
            index.add_symbols(f);
            todo.extend(f.dependency.iter().cloned());
            index
                .files
                .insert(name, (f.encode_to_vec(), f.dependency.clone()));
        }
        Ok(index)
    }

    fn add_symbols(&mut self, f: &FileDescriptorProto) {
        let file = f.name().to_string();
        let pkg = f.package();
        for m in &f.message_type {
            self.add_message(&file, pkg, m);
        }
        for e in &f.enum_type {
            self.symbols.insert(qualified(pkg, e.name()), file.clone());
        }
        for s in &f.service {
            let svc = qualified(pkg, s.name());
            for m in &s.method {
                self.symbols.insert(qualified(&svc, m.name()), file.clone());
            }
            self.symbols.insert(svc, file.clone());
        }
    }

    fn add_message(&mut self, file: &str, scope: &str, m: &DescriptorProto) {
        let name = qualified(scope, m.name());
        for nested in &m.nested_type {
            self.add_message(file, &name, nested);
        }
        for e in &m.enum_type {
            self.symbols
                .insert(qualified(&name, e.name()), file.to_string());
        }
        self.messages.insert(name.clone());
        self.symbols.insert(name, file.to_string());
    }

    /// `name` and every file it depends on, transitively, each once: `name` first.
    fn with_dependencies(&self, name: &str) -> Option<Vec<Vec<u8>>> {
        self.files.get(name)?;
        let (mut out, mut seen, mut todo) = (Vec::new(), HashSet::new(), vec![name.to_string()]);
        while let Some(n) = todo.pop() {
            if !seen.insert(n.clone()) {
                continue;
            }
            if let Some((bytes, deps)) = self.files.get(&n) {
                out.push(bytes.clone());
                todo.extend(deps.iter().rev().cloned());
            }
        }
        Some(out)
    }

    /// The answer to one request of the stream.
    pub fn answer(&self, req: &MessageRequest) -> MessageResponse {
        let files = |f: Option<Vec<Vec<u8>>>, what: String| match f {
            Some(file_descriptor_proto) => {
                MessageResponse::FileDescriptorResponse(r1::FileDescriptorResponse {
                    file_descriptor_proto,
                })
            }
            None => not_found(what),
        };
        match req {
            MessageRequest::FileByFilename(name) => {
                files(self.with_dependencies(name), format!("file {name:?}"))
            }
            MessageRequest::FileContainingSymbol(symbol) => files(
                self.symbols
                    .get(symbol.trim_start_matches('.'))
                    .and_then(|f| self.with_dependencies(f)),
                format!("symbol {symbol:?}"),
            ),
            MessageRequest::FileContainingExtension(e) => not_found(format!(
                "extension {} of {:?} (these services declare no extensions)",
                e.extension_number, e.containing_type
            )),
            MessageRequest::AllExtensionNumbersOfType(t) => {
                if self.messages.contains(t.trim_start_matches('.')) {
                    MessageResponse::AllExtensionNumbersResponse(r1::ExtensionNumberResponse {
                        base_type_name: t.clone(),
                        extension_number: vec![],
                    })
                } else {
                    not_found(format!("message type {t:?}"))
                }
            }
            MessageRequest::ListServices(_) => {
                MessageResponse::ListServicesResponse(r1::ListServiceResponse {
                    service: self
                        .services
                        .iter()
                        .map(|name| r1::ServiceResponse { name: name.clone() })
                        .collect(),
                })
            }
        }
    }

    /// The full response to `req`.
    fn respond(&self, req: r1::ServerReflectionRequest) -> r1::ServerReflectionResponse {
        let message_response = Some(match &req.message_request {
            Some(m) => self.answer(m),
            None => MessageResponse::ErrorResponse(r1::ErrorResponse {
                error_code: Code::InvalidArgument as i32,
                error_message: "message_request: expected one of file_by_filename, \
                                file_containing_symbol, file_containing_extension, \
                                all_extension_numbers_of_type, list_services; got none"
                    .into(),
            }),
        });
        r1::ServerReflectionResponse {
            valid_host: req.host.clone(),
            original_request: Some(req),
            message_response,
        }
    }
}

fn not_found(what: String) -> MessageResponse {
    MessageResponse::ErrorResponse(r1::ErrorResponse {
        error_code: Code::NotFound as i32,
        error_message: format!("{what} is not known to this server"),
    })
}

fn qualified(scope: &str, name: &str) -> String {
    if scope.is_empty() {
        name.to_string()
    } else {
        format!("{scope}.{name}")
    }
}

/// v1alpha and v1 messages are the same on the wire: one encodes into the other.
fn recode<A: Message, B: Message + Default>(a: &A) -> Result<B, Status> {
    B::decode(a.encode_to_vec().as_slice())
        .map_err(|e| Status::internal(format!("reflection message conversion: {e}")))
}

type Replies<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

/// The reflection service over an [`Index`], for both protocol versions.
#[derive(Debug, Clone)]
pub struct Reflection(Arc<Index>);

impl Reflection {
    /// Reflection for `services` (see [`Index::new`]).
    pub fn new(services: &[&str], sets: &[&[u8]]) -> anyhow::Result<Self> {
        Ok(Self(Arc::new(Index::new(services, sets)?)))
    }

    /// The `grpc.reflection.v1` service.
    pub fn v1(&self) -> r1::server_reflection_server::ServerReflectionServer<Self> {
        r1::server_reflection_server::ServerReflectionServer::new(self.clone())
    }

    /// The `grpc.reflection.v1alpha` service.
    pub fn v1alpha(&self) -> r1a::server_reflection_server::ServerReflectionServer<Self> {
        r1a::server_reflection_server::ServerReflectionServer::new(self.clone())
    }
}

#[tonic::async_trait]
impl r1::server_reflection_server::ServerReflection for Reflection {
    type ServerReflectionInfoStream = Replies<r1::ServerReflectionResponse>;

    async fn server_reflection_info(
        &self,
        req: Request<Streaming<r1::ServerReflectionRequest>>,
    ) -> Result<Response<Self::ServerReflectionInfoStream>, Status> {
        let index = self.0.clone();
        let replies = req.into_inner().map(move |r| r.map(|r| index.respond(r)));
        Ok(Response::new(Box::pin(replies)))
    }
}

#[tonic::async_trait]
impl r1a::server_reflection_server::ServerReflection for Reflection {
    type ServerReflectionInfoStream = Replies<r1a::ServerReflectionResponse>;

    async fn server_reflection_info(
        &self,
        req: Request<Streaming<r1a::ServerReflectionRequest>>,
    ) -> Result<Response<Self::ServerReflectionInfoStream>, Status> {
        let index = self.0.clone();
        let replies = req
            .into_inner()
            .map(move |r| recode(&r?).and_then(|r| recode(&index.respond(r))));
        Ok(Response::new(Box::pin(replies)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dice_proto::pb;

    fn agent_index() -> Index {
        Index::new(
            &["dice.v1.Agent", "grpc.health.v1.Health"],
            &[
                pb::FILE_DESCRIPTOR_SET,
                tonic_health::pb::FILE_DESCRIPTOR_SET,
            ],
        )
        .unwrap()
    }

    fn file_names(r: MessageResponse) -> Vec<String> {
        let MessageResponse::FileDescriptorResponse(f) = r else {
            panic!("expected files, got {r:?}");
        };
        f.file_descriptor_proto
            .iter()
            .map(|b| {
                FileDescriptorProto::decode(b.as_slice())
                    .unwrap()
                    .name()
                    .to_string()
            })
            .collect()
    }

    #[test]
    fn a_symbol_comes_with_its_dependencies_and_only_served_services_are_listed() {
        let index = agent_index();
        let sym = MessageRequest::FileContainingSymbol("dice.v1.ActRequest".into());
        assert_eq!(
            file_names(index.answer(&sym)),
            ["dice/v1/agent.proto", "dice/v1/tensor.proto"]
        );
        let by_method = MessageRequest::FileContainingSymbol("dice.v1.Agent.Act".into());
        assert_eq!(
            file_names(index.answer(&by_method))[0],
            "dice/v1/agent.proto"
        );
        let MessageResponse::ListServicesResponse(l) =
            index.answer(&MessageRequest::ListServices(String::new()))
        else {
            panic!("expected a service list");
        };
        let names: Vec<_> = l.service.into_iter().map(|s| s.name).collect();
        assert_eq!(names, ["dice.v1.Agent", "grpc.health.v1.Health"]);
        // The Env service is not served here, so neither it nor its file is known.
        for req in [
            MessageRequest::FileContainingSymbol("dice.v1.Env".into()),
            MessageRequest::FileByFilename("dice/v1/env.proto".into()),
        ] {
            let MessageResponse::ErrorResponse(e) = index.answer(&req) else {
                panic!("expected NOT_FOUND for {req:?}");
            };
            assert_eq!(e.error_code, Code::NotFound as i32);
        }
    }

    #[test]
    fn an_unknown_service_is_refused_at_start() {
        let e = Index::new(&["dice.v1.Nope"], &[pb::FILE_DESCRIPTOR_SET]).unwrap_err();
        assert!(e.to_string().contains("dice.v1.Nope"), "{e}");
    }
}

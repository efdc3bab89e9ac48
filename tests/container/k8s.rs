//! `deploy/k8s.yaml` (#23 item 5): it parses, its ConfigMap is a config the server accepts, and
//! every probe names a real endpoint on a real port: the ports the container declares are the
//! ones the config binds, each `httpGet` path answers on a live server (not 404), each `grpc`
//! probe's port is the gRPC port and grpc.health.v1 answers there. No Docker, no cluster.

use std::collections::BTreeMap;
use std::time::Duration;

use yaml_rust2::{Yaml, YamlLoader};

use crate::common::*;

fn manifest() -> Vec<Yaml> {
    let path = repo_root().join("deploy/k8s.yaml");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    YamlLoader::load_from_str(&text).unwrap_or_else(|e| panic!("deploy/k8s.yaml does not parse: {e}"))
}

fn kind<'a>(docs: &'a [Yaml], kind: &str) -> &'a Yaml {
    docs.iter().find(|d| d["kind"].as_str() == Some(kind)).unwrap_or_else(|| panic!("deploy/k8s.yaml has no {kind}"))
}

fn port_of(addr: &str) -> i64 {
    addr.rsplit(':').next().and_then(|p| p.parse().ok()).unwrap_or_else(|| panic!("no port in `{addr}`"))
}

/// A probe's or Service's port: a number, or the name of a declared container port.
fn resolve(port: &Yaml, declared: &BTreeMap<String, i64>, what: &str) -> i64 {
    match port {
        Yaml::Integer(n) => {
            assert!(declared.values().any(|p| p == n), "{what}: port {n} is not one the container declares ({declared:?})");
            *n
        }
        Yaml::String(name) => *declared.get(name).unwrap_or_else(|| panic!("{what}: port `{name}` names no container port ({declared:?})")),
        other => panic!("{what}: port {other:?} is neither a number nor a name"),
    }
}

#[tokio::test]
async fn k8s_manifest_parses_and_every_probe_names_a_real_endpoint_and_port() {
    bounded(async {
        let docs = manifest();
        let kinds: Vec<&str> = docs.iter().filter_map(|d| d["kind"].as_str()).collect();
        assert_eq!(kinds, ["ConfigMap", "Deployment", "Service"], "documents of deploy/k8s.yaml");

        // The ConfigMap's config: parses, passes `serve --check`, and says where the servers bind.
        let config_map = kind(&docs, "ConfigMap");
        let toml_text = config_map["data"]["vla-serve.toml"].as_str().expect("ConfigMap data vla-serve.toml");
        let config: toml::Value = toml::from_str(toml_text).expect("the ConfigMap's vla-serve.toml is TOML");
        let rest_port = port_of(config["server"]["rest_addr"].as_str().expect("server.rest_addr"));
        let grpc_port = port_of(config["server"]["grpc_addr"].as_str().expect("server.grpc_addr"));
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("vla-serve.toml");
        std::fs::write(&file, toml_text).unwrap();
        let check = std::process::Command::new(BIN).args(["serve", "--check", "--config"]).arg(&file).env("HF_HUB_OFFLINE", "1").output().unwrap();
        assert!(check.status.success(), "serve --check rejects the ConfigMap's config: {}", String::from_utf8_lossy(&check.stderr));

        let deployment = kind(&docs, "Deployment");
        let pod = &deployment["spec"]["template"]["spec"];
        let selector = &deployment["spec"]["selector"]["matchLabels"];
        assert_eq!(&deployment["spec"]["template"]["metadata"]["labels"]["app"], &selector["app"], "the selector matches the pod's labels");
        // The image runs as uid 10001 (docker/Dockerfile's USER); the pod says the same.
        assert_eq!(pod["securityContext"]["runAsUser"].as_i64(), Some(10001));
        let containers = pod["containers"].as_vec().expect("containers");
        assert_eq!(containers.len(), 1);
        let c = &containers[0];
        let env: BTreeMap<&str, &str> = c["env"].as_vec().unwrap().iter().map(|e| (e["name"].as_str().unwrap(), e["value"].as_str().unwrap_or(""))).collect();
        // The config the server reads is the ConfigMap's, mounted where VLA_SERVE_CONFIG points.
        let mounts: BTreeMap<&str, &str> =
            c["volumeMounts"].as_vec().unwrap().iter().map(|m| (m["name"].as_str().unwrap(), m["mountPath"].as_str().unwrap())).collect();
        assert_eq!(env.get("VLA_SERVE_CONFIG"), Some(&format!("{}/vla-serve.toml", mounts["config"]).as_str()));
        // A read-only root: the demo/cache directory must be on the writable emptyDir.
        assert_eq!(c["securityContext"]["readOnlyRootFilesystem"].as_bool(), Some(true));
        assert!(env.get("XDG_CACHE_HOME").is_some_and(|d| d.starts_with(mounts["tmp"])), "XDG_CACHE_HOME must be under the tmp emptyDir: {env:?}");

        let declared: BTreeMap<String, i64> =
            c["ports"].as_vec().expect("ports").iter().map(|p| (p["name"].as_str().unwrap().to_string(), p["containerPort"].as_i64().unwrap())).collect();
        assert_eq!(declared.get("rest"), Some(&rest_port), "containerPort rest = the config's rest_addr port");
        assert_eq!(declared.get("grpc"), Some(&grpc_port), "containerPort grpc = the config's grpc_addr port");

        // Every probe, against a live server (the demo on loopback) for its endpoint.
        let s = Server::demo().ready().await;
        let http = reqwest::Client::new();
        let mut probes = 0;
        for name in ["startupProbe", "readinessProbe", "livenessProbe"] {
            let probe = &c[name];
            if probe.is_badvalue() {
                continue;
            }
            probes += 1;
            if !probe["grpc"].is_badvalue() {
                // Kubernetes' grpc probe takes a number, not a name.
                let port = probe["grpc"]["port"].as_i64().unwrap_or_else(|| panic!("{name}: grpc.port must be a number"));
                assert_eq!(port, grpc_port, "{name}: grpc probe on {port}, the gRPC server is on {grpc_port}");
                let service = probe["grpc"]["service"].as_str().unwrap_or("").to_string();
                let channel = tonic::transport::Channel::from_shared(s.grpc.clone()).unwrap().connect().await.expect("connect gRPC");
                let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
                // gRPC health follows readiness within 100 ms: poll it (bounded).
                let serving = tonic_health::pb::health_check_response::ServingStatus::Serving as i32;
                let mut status = 0;
                for _ in 0..40 {
                    let answer = health.check(tonic_health::pb::HealthCheckRequest { service: service.clone() }).await;
                    status = answer.unwrap_or_else(|e| panic!("{name}: grpc.health.v1 Check({service:?}): {e}")).into_inner().status;
                    if status == serving {
                        break;
                    }
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                assert_eq!(status, serving, "{name}: grpc.health.v1 on the gRPC port");
            } else if !probe["httpGet"].is_badvalue() {
                let path = probe["httpGet"]["path"].as_str().unwrap_or_else(|| panic!("{name}: httpGet.path"));
                let port = resolve(&probe["httpGet"]["port"], &declared, name);
                assert_eq!(port, rest_port, "{name}: httpGet on {port}, REST is on {rest_port}");
                let r = http.get(format!("{}{path}", s.rest)).send().await.unwrap();
                assert_eq!(r.status(), 200, "{name}: GET {path} on a ready server");
            } else {
                panic!("{name}: neither grpc nor httpGet: {probe:?}");
            }
        }
        assert_eq!(probes, 3, "startup, readiness and liveness probes");

        // The Service forwards to ports the container declares.
        let service = kind(&docs, "Service");
        assert_eq!(&service["spec"]["selector"]["app"], &selector["app"]);
        for p in service["spec"]["ports"].as_vec().expect("Service ports") {
            let target = resolve(&p["targetPort"], &declared, "Service targetPort");
            assert_eq!(p["port"].as_i64(), Some(target), "Service port {p:?} keeps the container's port number");
        }
    })
    .await
}

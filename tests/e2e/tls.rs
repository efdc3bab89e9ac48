//! TLS on both front ends with a self-signed certificate made in the test (rcgen): TLS
//! clients that trust it are served; plaintext clients and clients that do not trust it are
//! not; a bad certificate file fails start-up naming it.

mod common;

use std::time::Duration;

use common::*;
use serde_json::{json, Value};

struct Certs {
    _dir: tempfile::TempDir,
    cert: std::path::PathBuf,
    key: std::path::PathBuf,
    pem: String,
}

fn self_signed() -> Certs {
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string(), "127.0.0.1".to_string()]).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (cert, key) = (dir.path().join("cert.pem"), dir.path().join("key.pem"));
    let pem = ck.cert.pem();
    std::fs::write(&cert, &pem).unwrap();
    std::fs::write(&key, ck.key_pair.serialize_pem()).unwrap();
    Certs { _dir: dir, cert, key, pem }
}

fn https(url: &str) -> String {
    url.replacen("http://", "https://", 1)
}

#[tokio::test]
async fn rest_and_grpc_speak_tls_with_the_configured_certificate() {
    bounded(async {
        let certs = self_signed();
        let s = Server::demo_with(&format!("[server]\ntls_cert = \"{}\"\ntls_key = \"{}\"\nauth_token = \"t0ken\"", certs.cert.display(), certs.key.display()));
        let (rest, grpc) = (https(&s.rest), https(&s.grpc));
        let c = reqwest::Client::builder().add_root_certificate(reqwest::Certificate::from_pem(certs.pem.as_bytes()).unwrap()).build().unwrap();
        let mut ready = false;
        for _ in 0..600 {
            if c.get(format!("{rest}/readyz")).send().await.is_ok_and(|r| r.status() == 200) {
                ready = true;
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        assert!(ready, "never ready over TLS; log:\n{}", s.log());
        let r = c.post(format!("{rest}/v1/predict")).bearer_auth("t0ken").json(&predict_body()).send().await.unwrap();
        assert_eq!(r.status(), 200);
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["shape"], json!([8, 7]));
        // The token still applies over TLS.
        assert_eq!(c.post(format!("{rest}/v1/predict")).json(&predict_body()).send().await.unwrap().status(), 401);
        // Plaintext HTTP to the TLS port gets no answer; nor does a client that does not trust the certificate.
        assert!(reqwest::Client::new()
            .get(format!("{}/healthz", s.rest))
            .timeout(Duration::from_secs(5))
            .send()
            .await
            .map(|r| r.status() != 200)
            .unwrap_or(true));
        assert!(reqwest::Client::new().get(format!("{rest}/healthz")).timeout(Duration::from_secs(5)).send().await.is_err());

        // gRPC over TLS, trusting the same certificate.
        let tls = tonic::transport::ClientTlsConfig::new().ca_certificate(tonic::transport::Certificate::from_pem(&certs.pem)).domain_name("localhost");
        let channel = tonic::transport::Channel::from_shared(grpc.clone()).unwrap().tls_config(tls).unwrap().connect().await.unwrap();
        let mut g = pb::policy_service_client::PolicyServiceClient::new(channel);
        let mut req = tonic::Request::new(pb::PredictRequest { observation: Some(observation(0)) });
        req.metadata_mut().insert("authorization", "Bearer t0ken".parse().unwrap());
        let chunk = g.predict(req).await.unwrap().into_inner().chunk.unwrap();
        assert_eq!(chunk.actions.iter().map(|a| a.to_bits()).collect::<Vec<_>>(), action_bits(&v), "TLS gRPC and TLS REST agree");
        // A plaintext gRPC client cannot talk to it.
        let plain = tonic::transport::Channel::from_shared(s.grpc.clone()).unwrap().connect_timeout(Duration::from_secs(5)).connect().await;
        if let Ok(ch) = plain {
            let mut g = pb::policy_service_client::PolicyServiceClient::new(ch);
            let mut req = tonic::Request::new(pb::PredictRequest { observation: Some(observation(0)) });
            req.set_timeout(Duration::from_secs(5));
            assert!(g.predict(req).await.is_err());
        }
    })
    .await
}

#[test]
fn a_missing_or_mismatched_certificate_fails_start_up_naming_the_file() {
    let certs = self_signed();
    let other = self_signed();
    let garbage = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(garbage.path(), "not a certificate").unwrap();
    let cases = [
        (certs.cert.with_file_name("absent.pem"), certs.key.clone(), "absent.pem"),
        (garbage.path().to_path_buf(), certs.key.clone(), "no certificate"),
        (certs.cert.clone(), other.key.clone(), "does not fit"),
    ];
    for (cert, key, want) in cases {
        let f = tempfile::Builder::new().suffix(".toml").tempfile().unwrap();
        std::fs::write(
            f.path(),
            format!(
                "[server]\nrest_addr = \"127.0.0.1:0\"\ngrpc_addr = \"127.0.0.1:0\"\ntls_cert = \"{}\"\ntls_key = \"{}\"\n{DEMO_MODEL}",
                cert.display(),
                key.display()
            ),
        )
        .unwrap();
        let out = std::process::Command::new(BIN).args(["serve", "--config"]).arg(f.path()).env_remove("VLA_SERVE_CONFIG").output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{want}");
        assert!(err.contains("server.tls_") && err.contains(want), "want `{want}` in: {err}");
    }
}

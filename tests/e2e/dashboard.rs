//! The dashboard: `GET /v1/dashboard` over HTTP, and the page at `/` in headless Chromium
//! (Debian's `chromium`; the browser tests print a notice and skip where it is absent).

mod common;

use std::path::Path;
use std::process::Command;

use common::{bounded, post, predict_body, Server};
use serde_json::{json, Value};
use vla_testkit::{skip, Missing};

const CHROMIUM: &str = "/usr/bin/chromium";

fn have_chromium() -> bool {
    let ok = Path::new(CHROMIUM).exists();
    if !ok {
        skip("dashboard browser test", &format!("{CHROMIUM} not installed (apt-get install chromium)"), Missing::Installable);
    }
    ok
}

/// Runs headless Chromium on `url` (bounded), after the page's scripts had 10 s of virtual time.
fn chromium(url: &str, extra: &[&str]) -> String {
    let profile = tempfile::tempdir().unwrap();
    let out = Command::new("timeout")
        .arg("90")
        .arg(CHROMIUM)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .args(["--virtual-time-budget=10000", "--window-size=1280,1100"])
        .args(extra)
        .arg(url)
        .output()
        .expect("run chromium");
    assert!(out.status.success(), "chromium failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The first `<svg class="{class}" ...>...</svg>` of `dom`.
fn svg<'a>(dom: &'a str, class: &str) -> &'a str {
    let start = dom.find(&format!("<svg class=\"{class}\"")).unwrap_or_else(|| panic!("no svg.{class} in:\n{dom}"));
    let end = dom[start..].find("</svg>").expect("closed svg") + start;
    &dom[start..end]
}

fn attr<'a>(tag: &'a str, name: &str) -> Option<&'a str> {
    let at = tag.find(&format!(" {name}=\""))? + name.len() + 3;
    tag[at..].split('"').next()
}

/// `(layer, entropy, triggered)` of every data point drawn in `svg`.
fn points(svg: &str) -> Vec<(u64, f64, bool)> {
    svg.split("<circle")
        .skip(1)
        .filter_map(|t| {
            let class = attr(t, "class")?;
            class
                .starts_with("point")
                .then(|| (attr(t, "data-layer").unwrap().parse().unwrap(), attr(t, "data-entropy").unwrap().parse().unwrap(), class.contains("triggered")))
        })
        .collect()
}

async fn rest_ok_count(s: &Server) -> u64 {
    let text = reqwest::get(format!("{}/metrics", s.rest)).await.unwrap().text().await.unwrap();
    let line = text.lines().find(|l| l.starts_with("vla_requests_total{model=\"demo\",api=\"rest\",code=\"ok\"}"));
    line.and_then(|l| l.rsplit(' ').next()?.parse().ok()).unwrap_or(0)
}

#[tokio::test]
async fn stats_report_traces_injections_latency_and_defaults() {
    bounded(async {
        let s = Server::demo().ready().await;
        let client = reqwest::Client::new();
        // γ = 0 fires at every deciding layer 0..=2, so layers 1..=3 are injected.
        for _ in 0..2 {
            let mut body = predict_body();
            body["uaor"] = json!({"gamma": 0.0});
            let (status, v) = post(&client, &format!("{}/v1/predict", s.rest), &body).await;
            assert_eq!(status, 200, "{v}");
        }
        let v: Value = client.get(format!("{}/v1/dashboard", s.rest)).send().await.unwrap().json().await.unwrap();
        let m = &v["models"][0];
        assert_eq!((m["name"].as_str(), m["state"].as_str()), (Some("demo"), Some("ready")));
        assert_eq!(m["uaor"], json!({"enabled": true, "gamma": 0.8, "alpha": 0.05, "trigger": "entropy", "window": [0, 2]}), "{m}");
        // One source for the window: /v1/models reports the same one, not `null`.
        let models: Value = client.get(format!("{}/v1/models", s.rest)).send().await.unwrap().json().await.unwrap();
        assert_eq!(models["models"][0]["info"]["default_uaor"]["window"], json!([0, 2]), "{models}");
        assert_eq!(m["samples"], 2);
        assert_eq!(m["injections"], json!([0, 2, 2, 2]));
        assert_eq!(m["recent"].as_array().unwrap().len(), 2);
        assert_eq!(m["recent"][0].as_array().unwrap().len(), 4);
        assert_eq!(m["latency"]["count"], 2);
        assert_eq!(m["latency"]["counts"].as_array().unwrap().iter().map(|c| c.as_u64().unwrap()).sum::<u64>(), 2);
        // The page itself is open; its data follows the server's token rule (tested below).
        let page = client.get(format!("{}/", s.rest)).send().await.unwrap();
        assert_eq!(page.status(), 200);
        assert!(page.text().await.unwrap().contains("/dashboard/app.js"));
        let js = client.get(format!("{}/dashboard/app.js", s.rest)).send().await.unwrap();
        assert!(js.headers()["content-type"].to_str().unwrap().starts_with("text/javascript"));
    })
    .await
}

#[tokio::test]
async fn page_draws_the_charts_and_submits_the_form() {
    if !have_chromium() {
        return;
    }
    bounded(async {
        let s = Server::demo().ready().await;
        let client = reqwest::Client::new();
        for g in [0.25, 0.3, 0.35] {
            let mut body = predict_body();
            body["uaor"] = json!({"gamma": g});
            assert_eq!(post(&client, &format!("{}/v1/predict", s.rest), &body).await.0, 200);
        }
        assert_eq!(rest_ok_count(&s).await, 3);
        let url = format!("{}/?run=1&gamma=0.2&alpha=0.1&trigger=entropy", s.rest);
        let dom = tokio::task::spawn_blocking(move || chromium(&url, &["--dump-dom"])).await.unwrap();

        // The live chart: one curve per traced forward (3 sent + the form's), 4 layers each.
        let live = svg(&dom, "entropy");
        let curves = live.matches("<polyline class=\"series\"").count();
        assert!(curves >= 3, "{curves} curves");
        assert_eq!(points(live).len(), 4 * curves);
        assert!(live.contains("class=\"gamma\"") && live.contains("γ = 0.8"), "the model's default γ line");
        assert_eq!(svg(&dom, "trigger-rate").matches("class=\"bar\"").count(), 4, "one bar per layer");
        assert!(dom.contains("γ = 0.8 · α = 0.05 · entropy"), "current γ/α shown");

        // The form's answer: the actions table and its trace at the requested γ = 0.2.
        assert!(dom.contains("id=\"result\" data-status=\"ok\""), "{dom}");
        assert_eq!(dom.matches("<tr><th>t=").count(), 8, "8 action rows");
        let answer = points(svg(&dom, "answer-trace"));
        assert_eq!(answer.len(), 4);
        for (layer, u, triggered) in answer {
            assert_eq!(triggered, u as f32 > 0.2 && layer < 3, "layer {layer} entropy {u}: the γ override reached the server");
        }
        assert_eq!(rest_ok_count(&s).await, 4, "the page sent exactly one request");

        // A screenshot: not blank, and the charts' blue is on it.
        let dir = tempfile::tempdir().unwrap();
        let shot = dir.path().join("dashboard.png");
        let (url, arg) = (format!("{}/", s.rest), format!("--screenshot={}", shot.display()));
        tokio::task::spawn_blocking(move || chromium(&url, &[&arg])).await.unwrap();
        let img = image::open(&shot).expect("a PNG screenshot").to_rgb8();
        assert_eq!(img.dimensions(), (1280, 1100));
        let blue = img.pixels().filter(|p| p.0 == [0x00, 0x72, 0xB2]).count();
        let colors: std::collections::HashSet<[u8; 3]> = img.pixels().map(|p| p.0).collect();
        assert!(blue > 500 && colors.len() > 50, "{blue} chart-blue pixels, {} colours", colors.len());
        if let Ok(keep) = std::env::var("VLA_DASHBOARD_SCREENSHOT") {
            std::fs::copy(&shot, keep).unwrap();
        }
    })
    .await
}

#[tokio::test]
async fn page_uses_the_bearer_token() {
    if !have_chromium() {
        return;
    }
    bounded(async {
        let s = Server::demo_with("[server]\nauth_token = \"s3cret\"\n").ready().await;
        let r = reqwest::get(format!("{}/v1/dashboard", s.rest)).await.unwrap();
        assert_eq!(r.status(), 401);
        let url = format!("{}/", s.rest);
        let dom = tokio::task::spawn_blocking(move || chromium(&url, &["--dump-dom"])).await.unwrap();
        assert!(dom.contains("unauthorized: enter the bearer token") && !dom.contains("model-card"), "{dom}");
        let url = format!("{}/?run=1#token=s3cret", s.rest);
        let dom = tokio::task::spawn_blocking(move || chromium(&url, &["--dump-dom"])).await.unwrap();
        assert!(dom.contains("data-model=\"demo\"") && dom.contains("id=\"result\" data-status=\"ok\""), "{dom}");
    })
    .await
}

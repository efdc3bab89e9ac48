//! Engine behaviour seen from outside: micro-batching is invisible in the answers, and
//! SIGTERM drains in-flight work and exits 0.

mod common;

use std::time::Duration;

use common::*;
use serde_json::{json, Value};

/// Requests that share a batch (same instruction and image sizes) but differ in proprio
/// and UaOR settings.
fn variant(i: usize) -> Value {
    let mut b = predict_body();
    b["proprio"] = json!(proprio(i as f32 * 0.07));
    match i % 3 {
        0 => {}
        1 => b["uaor"] = json!({"gamma": 0.3}),
        _ => b["uaor"] = json!({"enabled": false}),
    }
    b["trace"] = json!(i.is_multiple_of(2));
    b
}

#[tokio::test]
async fn batched_answers_are_bit_identical_to_solo_answers() {
    bounded(async {
        let s = Server::demo_with("[limits]\nmax_batch = 8\nbatch_wait_ms = 100\nqueue_depth = 64").ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        let n = 6;
        let mut solo = Vec::new();
        for i in 0..n {
            let (status, v) = post(&c, &url, &variant(i)).await;
            assert_eq!((status, v["batch_size"].as_u64()), (200, Some(1)), "{v}");
            solo.push(v);
        }
        let mut batched_once = false;
        for round in 0..3 {
            let calls: Vec<_> = (0..n)
                .map(|i| {
                    let (c, url, body) = (c.clone(), url.clone(), variant(i));
                    tokio::spawn(async move { post(&c, &url, &body).await })
                })
                .collect();
            for (i, h) in calls.into_iter().enumerate() {
                let (status, v) = h.await.unwrap();
                assert_eq!(status, 200, "{v}");
                batched_once |= v["batch_size"].as_u64().unwrap() > 1;
                assert_eq!(action_bits(&v), action_bits(&solo[i]), "round {round}, request {i}: batched answer differs from solo");
                assert_eq!(v.get("trace"), solo[i].get("trace"), "round {round}, request {i}");
            }
        }
        assert!(batched_once, "concurrent requests were never batched");
    })
    .await
}

#[tokio::test]
async fn different_instructions_are_not_batched_together_but_all_answer() {
    bounded(async {
        let s = Server::demo_with("[limits]\nmax_batch = 8\nbatch_wait_ms = 100").ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        let bodies: Vec<Value> = ["pick up the bowl", "open the top drawer and put the bowl inside", "pick up the bowl", "push the plate"]
            .iter()
            .map(|t| {
                let mut b = predict_body();
                b["instruction"] = json!(t);
                b
            })
            .collect();
        let calls: Vec<_> = bodies
            .iter()
            .cloned()
            .map(|b| {
                let (c, url) = (c.clone(), url.clone());
                tokio::spawn(async move { post(&c, &url, &b).await })
            })
            .collect();
        let mut answers = Vec::new();
        for h in calls {
            let (status, v) = h.await.unwrap();
            assert_eq!(status, 200, "{v}");
            answers.push(v);
        }
        for (b, v) in bodies.iter().zip(&answers) {
            let (_, solo) = post(&c, &url, b).await;
            assert_eq!(action_bits(v), action_bits(&solo));
        }
        assert!(answers[1]["batch_size"] == 1 && answers[3]["batch_size"] == 1, "{answers:?}");
    })
    .await
}

#[tokio::test]
async fn sigterm_drains_in_flight_requests_and_exits_zero() {
    bounded(async {
        // The request waits 400 ms in the batcher, so SIGTERM arrives while it is in flight.
        let mut s = Server::demo_with("[limits]\nmax_batch = 2\nbatch_wait_ms = 400").ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        let inflight = tokio::spawn({
            let (c, url) = (c.clone(), url.clone());
            async move { post(&c, &url, &predict_body()).await }
        });
        tokio::time::sleep(Duration::from_millis(100)).await;
        let status = tokio::task::spawn_blocking(move || {
            let st = s.terminate();
            (st, s)
        });
        let (code, v) = inflight.await.unwrap();
        assert_eq!(code, 200, "the in-flight request was not drained: {v}");
        let (exit, s) = status.await.unwrap();
        assert!(exit.success(), "exit {exit:?}; log:\n{}", s.log());
        assert!(s.log().contains("drained"), "{}", s.log());
        // Nothing listens any more.
        assert!(c.get(format!("{}/healthz", s.rest)).timeout(Duration::from_secs(2)).send().await.is_err());
    })
    .await
}

/// A `words`-word instruction, distinct per `tag` (so such requests never share a batch).
fn long_instruction(tag: usize, words: usize) -> String {
    (0..words).map(|w| format!("w{tag}x{w}")).collect::<Vec<_>>().join(" ")
}

#[tokio::test]
async fn an_instruction_over_the_token_limit_is_a_400_naming_it() {
    bounded(async {
        let s = Server::demo().ready().await;
        let c = reqwest::Client::new();
        let mut b = predict_body();
        b["instruction"] = json!(long_instruction(0, 300));
        let (status, v) = post(&c, &format!("{}/v1/predict", s.rest), &b).await;
        assert_eq!((status, v["error"]["field"].as_str()), (400, Some("instruction")), "{v}");
        let message = v["error"]["message"].as_str().unwrap_or_default();
        assert!(message.contains("at most 64") && message.contains("max_instruction_tokens"), "{message}");
        b["instruction"] = json!("pick up the black bowl");
        assert_eq!(post(&c, &format!("{}/v1/predict", s.rest), &b).await.0, 200);
    })
    .await
}

/// Admission by size: a short request sent while long ones queue is computed before them,
/// not after the whole burst (first in, first out would answer it last).
#[tokio::test]
async fn a_burst_of_long_requests_does_not_hold_a_short_one_behind_it() {
    bounded(async {
        let s = Server::with_config(&format!("[limits]\nmax_batch = 1\nbatch_wait_ms = 0\n{DEMO_MODEL}\nmax_instruction_tokens = 4000")).ready().await;
        let (c, url) = (reqwest::Client::new(), format!("{}/v1/predict", s.rest));
        let done = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let send = |tag: usize, body: Value| {
            let (c, url, done) = (c.clone(), url.clone(), done.clone());
            tokio::spawn(async move {
                let status = post(&c, &url, &body).await.0;
                done.lock().unwrap().push(tag);
                status
            })
        };
        let long: Vec<_> = (1..=6)
            .map(|i| {
                let mut b = predict_body();
                b["instruction"] = json!(long_instruction(i, 300));
                send(i, b)
            })
            .collect();
        tokio::time::sleep(Duration::from_millis(150)).await;
        let short = send(0, predict_body());
        assert_eq!(short.await.unwrap(), 200);
        for l in long {
            assert_eq!(l.await.unwrap(), 200, "long requests are served too");
        }
        let order = done.lock().unwrap().clone();
        let position = order.iter().position(|&t| t == 0).unwrap();
        assert!(position <= 2, "the short request finished at position {position} of {order:?}");
    })
    .await
}

//! Issue 22 end to end: the uncertainty every answer carries (REST, gRPC, openpi), its alerts
//! in `/metrics` and the dashboard; the per-stream action timeline (frozen prefix, cross-fade,
//! stated or estimated delay), its stateless REST form, and bad knobs answered in the stream.

mod common;

use common::*;
use serde_json::{json, Value};
use tokio_stream::StreamExt;

/// The tests that time or load the machine (π0's guided chunks, real server latency) take
/// turns, so one's latency is not another's compute.
static HEAVY: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// The demo model with extra model keys (after `[[models]]`).
fn demo_model_with(extra: &str) -> String {
    format!("[[models]]\nname = \"demo\"\nfamily = \"openvla-oft\"\ncheckpoint = \"builtin:demo\"\nnum_images = 2\n{extra}\n")
}

fn rows(c: &pb::ActionChunk) -> Vec<Vec<f64>> {
    c.actions.chunks(c.shape[1] as usize).map(<[f64]>::to_vec).collect()
}

fn json_rows(v: &Value) -> Vec<Vec<f64>> {
    v.as_array().unwrap().iter().map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()).collect()
}

#[tokio::test]
async fn every_rest_answer_carries_its_uncertainty_and_off_says_so() {
    bounded(async {
        let s = Server::with_config(&demo_model_with("[models.uncertainty]\nalert = 0.0\n")).ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        let mut body = predict_body();
        let (status, traced) = post(&c, &url, &body).await;
        assert_eq!(status, 200, "{traced}");
        body["trace"] = json!(false);
        let (_, plain) = post(&c, &url, &body).await;
        assert!(plain.get("trace").is_none());
        let u = &plain["uncertainty"];
        assert_eq!(u["computed"], json!(true), "{u}");
        // The mean over the deciding layers (all but the last) of the traced answer.
        let layers = traced["trace"]["layers"].as_array().unwrap();
        let deciding: Vec<f64> = layers[..layers.len() - 1].iter().map(|l| l["entropy"].as_f64().unwrap()).collect();
        let mean = deciding.iter().sum::<f64>() / deciding.len() as f64;
        assert!((u["mean_entropy"].as_f64().unwrap() - mean).abs() < 1e-5, "{u} vs {mean}");
        assert_eq!(u["deciding_layers"], json!(deciding.len()));
        assert_eq!(u["injected_layers"].as_u64(), Some(injected_layers(&traced).len() as u64));
        assert_eq!((u["alert"].clone(), plain["needs_attention"].clone()), (json!(0.0), json!(true)));
        assert_eq!(plain["uncertainty"], traced["uncertainty"], "a trace changes nothing");

        body["uaor"] = json!({"enabled": false});
        let (_, off) = post(&c, &url, &body).await;
        let u = &off["uncertainty"];
        assert_eq!((u["computed"].clone(), u["mean_entropy"].clone(), off["needs_attention"].clone()), (json!(false), Value::Null, json!(false)), "{u}");
        assert!(u["reason"].as_str().unwrap().contains("off"));

        let text = wait_for_metric(&s, "vla_uncertainty_alerts_total{model=\"demo\"} 2").await;
        assert!(text.contains("vla_uncertainty_mean_entropy_count{model=\"demo\"} 2"), "{text}");
        let dash: Value = c.get(format!("{}/v1/dashboard", s.rest)).send().await.unwrap().json().await.unwrap();
        let alerts = &dash["models"][0]["alerts"];
        assert_eq!((alerts["count"].clone(), alerts["threshold"].clone()), (json!(2), json!(0.0)), "{alerts}");
        assert_eq!(alerts["recent"].as_array().map(Vec::len), Some(2));
    })
    .await
}

#[tokio::test]
async fn grpc_answers_carry_uncertainty_and_the_timeline() {
    bounded(async {
        let s = Server::demo().ready().await;
        let mut g = grpc_client(&s).await;
        let mut o = observation(0);
        o.trace = false;
        let chunk = g.predict(pb::PredictRequest { observation: Some(o.clone()) }).await.unwrap().into_inner().chunk.unwrap();
        let u = chunk.uncertainty.unwrap();
        assert!(u.computed && u.mean_entropy.is_some() && u.deciding_layers == 3 && u.alert.is_none(), "{u:?}");
        assert!(!chunk.needs_attention);
        o.uaor = Some(pb::UaorOverrides { enabled: Some(false), ..Default::default() });
        let off = g.predict(pb::PredictRequest { observation: Some(o) }).await.unwrap().into_inner().chunk.unwrap();
        let u = off.uncertainty.unwrap();
        assert!(!u.computed && u.mean_entropy.is_none() && !u.reason.is_empty(), "{u:?}");
        let t = off.timeline.unwrap();
        assert_eq!((t.start_timestep, t.delay_steps, t.frozen_steps, t.join.as_str()), (0, 0, 0, "none"));
    })
    .await
}

/// Frames at steps 0, 3, 6, ... with a stated delay of 2: each chunk's first two rows are the
/// previous chunk's rows for those steps, bit for bit, and the overlap after them is faded.
#[tokio::test]
async fn a_session_freezes_the_delay_and_cross_fades_the_overlap() {
    bounded(async {
        let s = Server::demo().ready().await;
        let mut g = grpc_client(&s).await;
        let frames: Vec<pb::Observation> = (0..4u64)
            .map(|i| {
                let mut o = observation(i * 3);
                o.proprio = proprio(i as f32 * 0.05);
                o.delay_steps = Some(2);
                o
            })
            .collect();
        let mut out = g.session(tokio_stream::iter(frames)).await.unwrap().into_inner();
        let mut chunks = Vec::new();
        while let Some(c) = out.next().await {
            chunks.push(c.unwrap());
        }
        assert_eq!(chunks.len(), 4);
        let t0 = chunks[0].timeline.clone().unwrap();
        assert_eq!((t0.frozen_steps, t0.blended_steps, t0.join.as_str()), (0, 0, "crossfade"), "nothing committed yet");
        for w in chunks.windows(2) {
            let (prev, next) = (rows(&w[0]), rows(&w[1]));
            let t = w[1].timeline.clone().unwrap();
            assert_eq!((t.start_timestep, t.delay_steps, t.delay_estimated, t.frozen_steps), (w[1].timestep, 2, false, 2), "{t:?}");
            // Overlap: previous rows 3..8 are this chunk's rows 0..5; 2 frozen, 3 blended.
            assert_eq!(t.blended_steps, 3);
            assert_eq!(&next[..2], &prev[3..5], "the frozen rows are the committed ones exactly");
            assert_ne!(next[2], prev[5]);
        }
    })
    .await
}

#[tokio::test]
async fn bad_timeline_knobs_are_answered_in_the_stream_and_it_serves_on() {
    bounded(async {
        let s = Server::demo().ready().await;
        let mut g = grpc_client(&s).await;
        let with = |t: u64, f: &dyn Fn(&mut pb::Observation)| {
            let mut o = observation(t);
            f(&mut o);
            o
        };
        let frames = vec![
            with(1, &|o| o.delay_steps = Some(8)),
            with(2, &|o| o.crossfade = Some(pb::CrossfadeOverrides { schedule: 9, execution_horizon: None })),
            with(3, &|o| o.rtc = Some(pb::RtcOverrides::default())),
            with(4, &|o| o.prev_actions = vec![0.0; 6]),
            with(5, &|o| o.control_hz = Some(-1.0)),
            with(6, &|o| o.delay_steps = Some(1)),
        ];
        let mut out = g.session(tokio_stream::iter(frames)).await.unwrap().into_inner();
        let mut fields = Vec::new();
        while let Some(c) = out.next().await {
            let c = c.unwrap();
            fields.push(c.error.map(|e| (e.code, e.field)));
        }
        let bad = |f: &str| Some(("invalid_argument".to_string(), f.to_string()));
        assert_eq!(fields, vec![bad("delay_steps"), bad("crossfade.schedule"), bad("rtc"), bad("prev_actions"), bad("control_hz"), None]);
    })
    .await
}

#[tokio::test]
async fn rest_joins_statelessly_with_prev_actions() {
    bounded(async {
        let s = Server::demo().ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        let (_, first) = post(&c, &url, &predict_body()).await;
        let prev = json_rows(&first["actions"]);
        let mut body = predict_body();
        body["proprio"] = json!(proprio(0.1));
        body["timestep"] = json!(40);
        body["delay_steps"] = json!(3);
        body["prev_actions"] = json!(prev[2..].to_vec());
        body["crossfade"] = json!({"schedule": "exp", "execution_horizon": 5});
        let (status, joined) = post(&c, &url, &body).await;
        assert_eq!(status, 200, "{joined}");
        let t = &joined["timeline"];
        assert_eq!(t, &json!({"start_timestep": 40, "delay_steps": 3, "delay_estimated": false, "frozen_steps": 3, "blended_steps": 2, "join": "crossfade"}));
        assert_eq!(&json_rows(&joined["actions"])[..3], &prev[2..5]);

        for (key, value, field) in [
            ("prev_actions", json!([[0.0, 0.0]]), "prev_actions[0]"),
            ("prev_actions", json!([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 9.0]]), "prev_actions[0][6]"),
            ("delay_steps", json!(8), "delay_steps"),
            ("crossfade", json!({"schedule": "cosine"}), "crossfade.schedule"),
            ("rtc", json!({"max_guidance": 5.0}), "rtc"),
        ] {
            let mut b = predict_body();
            b[key] = value;
            let (status, e) = post(&c, &url, &b).await;
            assert_eq!((status, e["error"]["field"].as_str()), (400, Some(field)), "{e}");
        }
    })
    .await
}

/// With a control rate and no stated delay, the server turns its running latency into d.
#[tokio::test]
async fn the_delay_is_estimated_from_latency_and_the_control_rate() {
    bounded(async {
        let s = Server::with_config(&demo_model_with("[models.chunking]\ncontrol_hz = 100000.0\ncrossfade = \"linear\"\n")).ready().await;
        let mut g = grpc_client(&s).await;
        let frames: Vec<pb::Observation> = (0..3u64).map(|t| observation(t + 1)).collect();
        let mut out = g.session(tokio_stream::iter(frames)).await.unwrap().into_inner();
        let mut last = None;
        while let Some(c) = out.next().await {
            last = Some(c.unwrap());
        }
        let t = last.unwrap().timeline.unwrap();
        // Any latency at 100 kHz is many steps: d is cut to the horizon's last step.
        assert!(t.delay_estimated && t.delay_steps == 7, "{t:?}");
        assert_eq!(t.frozen_steps, 7, "the previous chunk's 7 remaining steps are all due");
    })
    .await
}

/// The tiny π0 fixture with UaOR off (the reference's setting).
fn pi0_server(extra: &str) -> Server {
    let tiny = fixture_dir("pi0").join("tiny");
    Server::with_config(&format!(
        "[[models]]\nname = \"pi0\"\nfamily = \"pi0\"\ncheckpoint = \"{}\"\n[models.uaor]\nenabled = false\n{extra}\n",
        tiny.display()
    ))
}

/// A `/v1/predict` body for the fixture's observation `i`, with its committed noise.
fn pi0_body(i: usize) -> Value {
    let exp = fixture_expected("pi0");
    let obs = &exp["observations"][i];
    let images: Vec<Value> =
        obs["images"].as_array().unwrap().iter().map(|f| json!({"png": b64(&std::fs::read(fixture_dir("pi0").join(f.as_str().unwrap())).unwrap())})).collect();
    let noise = candle_core::Tensor::read_npy(fixture_dir("pi0").join(format!("obs{i}_noise.npy"))).unwrap();
    json!({"instruction": obs["instruction"], "images": images, "proprio": obs["state"], "noise": noise.flatten_all().unwrap().to_vec1::<f32>().unwrap()})
}

/// RTC against `tools/reference/pi0_rtc_fixtures.py` (torch.autograd through the reference
/// expert): the same noise, committed actions, d, s and β give the same chunk, for the exp and
/// linear schedules (the exp one once divided by e^e − 1 instead of e − 1: W ~8× too small).
#[tokio::test]
async fn rtc_matches_the_pytorch_reference() {
    bounded(async {
        let _turn = HEAVY.lock().await;
        let s = pi0_server("").ready().await;
        let fixture: Value = serde_json::from_str(&std::fs::read_to_string(fixture_dir("pi0").join("rtc.json")).unwrap()).unwrap();
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        let d = fixture["delay_steps"].as_u64().unwrap() as usize;
        for case in fixture["cases"].as_array().unwrap() {
            let mut body = pi0_body(0);
            body["prev_actions"] = fixture["prev_actions"].clone();
            body["delay_steps"] = json!(d);
            body["rtc"] = json!({"schedule": case["schedule"], "max_guidance": fixture["max_guidance"], "execution_horizon": fixture["execution_horizon"]});
            let (status, answer) = post(&c, &url, &body).await;
            assert_eq!(status, 200, "{answer}");
            let err = max_rel(&answer["actions"], &case["served"]);
            assert!(err <= 1e-4, "{}: relative error {err}", case["schedule"]);
            assert_eq!(&json_rows(&answer["actions"])[..d], &json_rows(&fixture["prev_actions"])[..d], "frozen rows exact");
            let t = &answer["timeline"];
            assert_eq!((t["join"].as_str(), t["frozen_steps"].as_u64()), (Some("rtc"), Some(d as u64)), "{t}");
            eprintln!("rtc {}: rel err {err:.2e}, model {:.1} ms", case["schedule"], answer["timing_ms"]["model"]);
        }
        let (_, plain) = post(&c, &url, &pi0_body(0)).await;
        assert!(max_rel(&plain["actions"], &fixture["unguided"]) <= 1e-4);
        eprintln!("unguided: model {:.1} ms", plain["timing_ms"]["model"]);
    })
    .await
}

/// The cost of one RTC-guided denoising step against an unguided one (BENCHMARKS.md, issue 22):
/// `timing_ms.model` at 10 and 2 Euler steps, best of three each, so the prefix pass cancels
/// out of (T₁₀ − T₂)/8. Run on demand: it only prints.
#[tokio::test]
#[ignore = "timing: cargo test --release -p vla-serve --test e2e_chunking rtc_step_cost -- --ignored --nocapture"]
async fn rtc_step_cost() {
    bounded(async {
        let _turn = HEAVY.lock().await;
        let s = pi0_server("").ready().await;
        let fixture: Value = serde_json::from_str(&std::fs::read_to_string(fixture_dir("pi0").join("rtc.json")).unwrap()).unwrap();
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        let body = |guided: bool, steps: u32| {
            let mut b = pi0_body(0);
            b["steps"] = json!(steps);
            if guided {
                b["prev_actions"] = fixture["prev_actions"].clone();
                b["delay_steps"] = fixture["delay_steps"].clone();
                b["rtc"] = json!({"schedule": "exp", "max_guidance": 5.0, "execution_horizon": fixture["execution_horizon"]});
            }
            b
        };
        // Warm-up: the first guided request also reads the plain-op expert.
        for guided in [false, true] {
            post(&c, &url, &body(guided, 1)).await;
        }
        let mut best = std::collections::BTreeMap::new();
        for _ in 0..3 {
            for guided in [false, true] {
                for steps in [2u32, 10] {
                    let (status, a) = post(&c, &url, &body(guided, steps)).await;
                    assert_eq!(status, 200, "{a}");
                    let ms = a["timing_ms"]["model"].as_f64().unwrap();
                    let e = best.entry((guided, steps)).or_insert(f64::INFINITY);
                    *e = f64::min(*e, ms);
                }
            }
        }
        let per_step = |guided: bool| (best[&(guided, 10)] - best[&(guided, 2)]) / 8.0;
        let (plain, rtc) = (per_step(false), per_step(true));
        eprintln!("pi0 tiny model ms (best of 3): {best:?}");
        eprintln!("per denoising step: unguided {plain:.2} ms, RTC-guided {rtc:.2} ms ({:.1}x)", rtc / plain);
    })
    .await
}

/// A simulated robot on a virtual clock at a fixed control rate, against one `Session`: every
/// `every` steps it sends the observation of that step, and the answer lands some steps later
/// ([`Landing`]: a stated latency, or the server's real one), while it keeps executing the
/// chunk it has. It switches to the
/// new chunk then, indexing it by the robot's clock (row = step − start_timestep).
struct Robot {
    /// One executed action per control step, with the chunk and row it came from.
    executed: Vec<(Vec<f64>, usize, usize)>,
    /// Control steps at which a new chunk took over.
    switches: Vec<usize>,
    /// Every answer's frozen rows equalled what the robot had executed at those steps.
    frozen_exact: bool,
    /// Per joined answer: the server's d, whether it estimated it, and the steps that passed.
    delays: Vec<(usize, bool, usize)>,
}

/// When an answer lands on the robot's clock.
#[derive(Clone, Copy)]
enum Landing {
    /// A fixed number of steps after its observation (a virtual latency).
    After(usize),
    /// The control steps that really passed at `hz` while the server answered (wall time).
    Measured { hz: f64 },
}

async fn run_robot(s: &Server, frame: impl Fn(usize) -> pb::Observation, landing: Landing, every: usize, chunks: usize) -> Robot {
    let mut g = grpc_client(s).await;
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let mut answers = g.session(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    let mut robot = Robot { executed: vec![], switches: vec![], frozen_exact: true, delays: vec![] };
    let mut current: Option<(usize, Vec<Vec<f64>>)> = None;
    // The robot observes every `every` steps, or as soon as the last answer has landed.
    let mut t = 0;
    for k in 0..chunks {
        let sent = std::time::Instant::now();
        tx.send(frame(t)).await.unwrap();
        let c = answers.next().await.unwrap().unwrap();
        let waited = sent.elapsed().as_secs_f64();
        assert!(c.error.is_none(), "{:?}", c.error);
        let timeline = c.timeline.clone().unwrap();
        assert_eq!(timeline.start_timestep as usize, t);
        let rows = rows(&c);
        let delay = match landing {
            Landing::After(d) => d,
            Landing::Measured { hz } => (waited * hz).ceil() as usize,
        };
        // The first chunk has nothing to join: the robot waits for it and starts at once.
        let switch = if current.is_none() { t } else { t + delay };
        if let Some((start, prev)) = &current {
            assert!(switch <= start + prev.len(), "chunk {k} landed at step {switch}, after the previous chunk ran out at {}", start + prev.len());
            robot.delays.push((timeline.delay_steps as usize, timeline.delay_estimated, delay));
        }
        while robot.executed.len() < switch {
            let (start, prev) = current.as_ref().unwrap();
            let step = robot.executed.len();
            robot.executed.push((prev[step - start].clone(), k - 1, step - start));
        }
        // A frozen row is what the robot executed at its step, or (where the answer landed
        // before that step) what it was about to execute from the previous chunk.
        for (i, row) in rows.iter().enumerate().take(timeline.frozen_steps as usize) {
            let committed = match (robot.executed.get(t + i), &current) {
                (Some(e), _) => Some(&e.0),
                (None, Some((start, prev))) => prev.get(t + i - start),
                (None, None) => None,
            };
            robot.frozen_exact &= committed == Some(row);
        }
        robot.switches.push(switch);
        current = Some((t, rows));
        t = (t + every).max(switch);
    }
    let (start, last) = current.unwrap();
    while robot.executed.len() < start + last.len() {
        let step = robot.executed.len();
        robot.executed.push((last[step - start].clone(), chunks - 1, step - start));
    }
    robot
}

impl Robot {
    /// The largest change between consecutive executed actions from each switch to the end of
    /// the overlap it blends (`window` steps), over all switches but the first.
    fn max_switch_jump(&self, window: usize) -> f64 {
        let actions: Vec<Vec<f64>> = self.executed.iter().map(|e| e.0.clone()).collect();
        self.switches[1..].iter().map(|&s| vla_models::chunking::max_jump(&actions[s - 1..(s + window).min(actions.len())])).fold(0.0, f64::max)
    }

    /// One action per step, each the next row of its chunk or the start of a later one.
    fn assert_no_gaps(&self) {
        for w in self.executed.windows(2) {
            let ((_, c0, r0), (_, c1, r1)) = (&w[0], &w[1]);
            assert!((c1 == c0 && *r1 == r0 + 1) || c1 > c0, "step after chunk {c0} row {r0} is chunk {c1} row {r1}");
        }
    }
}

/// The OFT robot's observation at control step `t`: no trace, a proprio that moves with `t`.
fn oft_frame(t: usize) -> pb::Observation {
    let mut o = observation(t as u64);
    o.trace = false;
    o.proprio = proprio((t as f32 * 0.37).sin() * 0.3);
    o
}

/// OpenVLA-OFT (the demo, horizon 8): a delay of 30 % of the horizon (3 steps at 20 Hz =
/// 150 ms), a new chunk every 4 steps; cross-fade against plain switching.
#[tokio::test]
async fn a_simulated_robot_switches_more_smoothly_with_a_cross_fade() {
    bounded(async {
        let s = Server::demo().ready().await;
        let (delay, every, chunks) = (3usize, 4usize, 12usize);
        let frame = |join: bool| {
            move |t: usize| {
                let mut o = oft_frame(t);
                if join {
                    o.delay_steps = Some(delay as u32);
                    o.crossfade = Some(pb::CrossfadeOverrides { schedule: pb::Schedule::Linear as i32, execution_horizon: None });
                }
                o
            }
        };
        let plain = run_robot(&s, frame(false), Landing::After(delay), every, chunks).await;
        let faded = run_robot(&s, frame(true), Landing::After(delay), every, chunks).await;
        for r in [&plain, &faded] {
            r.assert_no_gaps();
            assert_eq!(r.executed.len(), (chunks - 1) * every + 8, "every control step gets exactly one action");
        }
        assert!(faded.frozen_exact, "the executed actions at each switch are the frozen prefix");
        let window = 8 - every - delay + 1;
        let (p, f) = (plain.max_switch_jump(window), faded.max_switch_jump(window));
        eprintln!("OFT demo: max jump at switches plain {p:.4}, cross-fade {f:.4}");
        assert!(f < p, "cross-fade {f} vs plain {p}");
    })
    .await
}

/// The OFT robot against a server slowed for real: with `max_batch = 2` a lone frame waits out
/// the batcher's 120 ms window (`batch_wait_ms`, the injected latency) before the model runs,
/// and no frame states its delay: each frame sends the robot's control rate, and the server
/// estimates d from its running latency. The rate is set so that the measured latency is 30 %
/// of the 8-step horizon (2.4 steps; 20 Hz where the demo model runs in ~0 ms, ~9 Hz on a
/// loaded 2-core machine). The robot switches when each answer really lands (its wall time in
/// control steps); plain switching (schedule `zeros`) against a linear cross-fade.
#[tokio::test]
async fn a_simulated_robot_against_real_server_latency() {
    bounded(async {
        let _turn = HEAVY.lock().await;
        let s = Server::demo_with("[limits]\nmax_batch = 2\nbatch_wait_ms = 120").ready().await;
        let mut g = grpc_client(&s).await;
        let mut latency = Vec::new();
        for i in 0..4 {
            let sent = std::time::Instant::now();
            g.predict(pb::PredictRequest { observation: Some(observation(0)) }).await.unwrap();
            if i > 0 {
                latency.push(sent.elapsed().as_secs_f64());
            }
        }
        latency.sort_by(f64::total_cmp);
        assert!(latency[0] >= 0.12, "the batcher's window is the floor of the latency: {latency:?}");
        let hz = (2.4 / latency[1]).min(20.0);
        let (every, chunks) = (3usize, 10usize);
        let frame = |schedule: pb::Schedule| {
            move |t: usize| {
                let mut o = oft_frame(t);
                o.control_hz = Some(hz);
                o.crossfade = Some(pb::CrossfadeOverrides { schedule: schedule as i32, execution_horizon: None });
                o
            }
        };
        let landing = Landing::Measured { hz };
        let plain = run_robot(&s, frame(pb::Schedule::Zeros), landing, every, chunks).await;
        let faded = run_robot(&s, frame(pb::Schedule::Linear), landing, every, chunks).await;
        for r in [&plain, &faded] {
            r.assert_no_gaps();
            // With no gaps, ending on the last chunk's last row: every step got exactly one action.
            let last = r.executed.last().map(|e| (e.1, e.2));
            assert_eq!(last, Some((chunks - 1, 7)), "every control step gets exactly one action");
            assert!(r.frozen_exact, "the executed actions at each switch are the frozen prefix");
            // The running latency is ~2.4 steps: d is estimated, never stated, and not 0.
            assert!(r.delays.iter().all(|&(d, estimated, _)| estimated && d >= 2), "{:?}", r.delays);
        }
        let (p, f) = (plain.max_switch_jump(2), faded.max_switch_jump(2));
        eprintln!("OFT demo, real latency {:.0} ms at {hz:.1} Hz: (server d, estimated, steps passed) {:?}", latency[1] * 1e3, faded.delays);
        eprintln!("OFT demo, real latency: max jump at switches plain {p:.4}, cross-fade {f:.4}");
        assert!(f < p, "cross-fade {f} vs plain {p}");
    })
    .await
}

/// π0 (the tiny fixture, horizon 50): a delay of 15 steps (30 %), a new chunk every 25 steps;
/// RTC guidance against plain switching.
#[tokio::test]
async fn a_simulated_robot_switches_more_smoothly_with_rtc() {
    bounded(async {
        let _turn = HEAVY.lock().await;
        let s = pi0_server("").ready().await;
        let body = pi0_body(0);
        let images: Vec<pb::Image> = body["images"]
            .as_array()
            .unwrap()
            .iter()
            .map(|im| {
                let data = base64::Engine::decode(&base64::engine::general_purpose::STANDARD, im["png"].as_str().unwrap()).unwrap();
                pb::Image { data: Some(pb::image::Data::Encoded(pb::EncodedImage { format: pb::ImageFormat::Png as i32, data })) }
            })
            .collect();
        let state: Vec<f32> = body["proprio"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
        let (delay, every, chunks) = (15usize, 25usize, 4usize);
        let frame = |rtc: bool| {
            let (images, state, instruction) = (images.clone(), state.clone(), body["instruction"].as_str().unwrap().to_string());
            move |t: usize| {
                let proprio = state.iter().enumerate().map(|(i, v)| v + 0.05 * ((t + i) as f32 * 0.3).sin()).collect();
                let mut o = pb::Observation {
                    model: "pi0".into(),
                    instruction: instruction.clone(),
                    images: images.clone(),
                    proprio,
                    timestep: t as u64,
                    seed: Some(t as u64 + 1),
                    ..Default::default()
                };
                if rtc {
                    o.delay_steps = Some(delay as u32);
                    o.rtc = Some(pb::RtcOverrides { schedule: pb::Schedule::Exp as i32, max_guidance: Some(5.0), ..Default::default() });
                }
                o
            }
        };
        let plain = run_robot(&s, frame(false), Landing::After(delay), every, chunks).await;
        let guided = run_robot(&s, frame(true), Landing::After(delay), every, chunks).await;
        for r in [&plain, &guided] {
            r.assert_no_gaps();
            assert_eq!(r.executed.len(), (chunks - 1) * every + 50, "every control step gets exactly one action");
        }
        assert!(guided.frozen_exact, "the executed actions at each switch are the frozen prefix");
        let (p, g) = (plain.max_switch_jump(2), guided.max_switch_jump(2));
        eprintln!("pi0 tiny: max jump at switches plain {p:.4}, RTC {g:.4}");
        assert!(g < p, "RTC {g} vs plain {p}");
    })
    .await
}

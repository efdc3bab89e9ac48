//! `vla-serve calibrate`, `predict --record` and `vla-serve trace --plot` through the real
//! binary on the tiny OpenVLA-OFT (the demo model's architecture and weights).

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::{b64, bounded, png, post, proprio, Server, BIN};
use serde_json::{json, Value};

const INSTRUCTIONS: [&str; 4] = ["pick up the black bowl", "open the top drawer", "put the cream cheese in the bowl", "turn on the stove"];

fn run(args: &[&str]) -> Output {
    Command::new(BIN).args(args).env("RUST_LOG", "warn").output().expect("run vla-serve")
}

fn ok(out: Output) -> String {
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).expect("UTF-8 stdout")
}

fn s(p: &Path) -> &str {
    p.to_str().expect("UTF-8 path")
}

/// A tiny OpenVLA-OFT checkpoint (the demo's seed) and a config serving it as `demo`.
fn setup(tmp: &Path) -> (PathBuf, String) {
    let ckpt = tmp.join("ckpt");
    ok(run(&["synth", "openvla-oft", "--size", "tiny", "--dtype", "f32", "--seed", "0", "--out", s(&ckpt)]));
    let config = format!(
        "# calibration test config\n[[models]]\nname = \"demo\"\ncheckpoint = \"{}\" # the tiny model\nnum_images = 2\n\n[models.uaor]\nalpha = 0.07\n",
        s(&ckpt)
    );
    (ckpt, config)
}

/// Writes step `i` in the documented folder format, as a client would by hand.
fn write_step(dir: &Path, i: usize) {
    let step = dir.join(format!("{i:06}"));
    std::fs::create_dir_all(&step).unwrap();
    std::fs::write(step.join("primary.png"), png(224, 224, (i * 37) as u8)).unwrap();
    std::fs::write(step.join("wrist.png"), png(160, 120, (i * 11 + 5) as u8)).unwrap();
    let file = json!({"instruction": INSTRUCTIONS[i % 4], "proprio": proprio(i as f32 * 0.05), "images": ["primary.png", "wrist.png"]});
    std::fs::write(step.join("observation.json"), file.to_string()).unwrap();
}

/// Every step folder's observation as a `/v1/predict` body with UaOR measuring only.
fn bodies(dir: &Path) -> Vec<Value> {
    let mut steps: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    steps.sort();
    steps
        .iter()
        .map(|step| {
            let f: Value = serde_json::from_str(&std::fs::read_to_string(step.join("observation.json")).unwrap()).unwrap();
            let images: Vec<Value> =
                f["images"].as_array().unwrap().iter().map(|n| json!({"png": b64(&std::fs::read(step.join(n.as_str().unwrap())).unwrap())})).collect();
            json!({"instruction": f["instruction"], "images": images, "proprio": f["proprio"], "trace": true, "uaor": {"trigger": "none"}})
        })
        .collect()
}

/// Records 3 observations through a running server with `predict --server --record`.
async fn record_through_server(config: &str, obs: &Path, tmp: &Path) {
    let server = Server::with_config(config).ready().await;
    for (i, instruction) in INSTRUCTIONS.iter().take(3).enumerate() {
        let (a, b) = (tmp.join(format!("rec{i}_a.png")), tmp.join(format!("rec{i}_b.png")));
        std::fs::write(&a, png(224, 224, 100 + i as u8)).unwrap();
        std::fs::write(&b, png(224, 224, 200 + i as u8)).unwrap();
        let p: Vec<String> = proprio(-0.1 * i as f32).iter().map(f32::to_string).collect();
        let grpc = server.grpc.clone();
        let args = [
            "predict",
            "--server",
            &grpc,
            "--instruction",
            instruction,
            "--image",
            s(&a),
            "--image",
            s(&b),
            "--proprio",
            &p.join(","),
            "--json",
            "--record",
            s(obs),
        ];
        ok(run(&args));
    }
    assert_eq!(std::fs::read_dir(obs).unwrap().count(), 3, "one step folder per answered predict");
    assert!(obs.join("000002/observation.json").is_file());
}

#[tokio::test]
async fn calibrated_gamma_hits_the_target_rate_on_the_server() {
    bounded(async {
        let tmp = tempfile::tempdir().unwrap();
        let (_, config) = setup(tmp.path());
        let obs = tmp.path().join("obs");
        record_through_server(&config, &obs, tmp.path()).await;
        // The recorder continues after the recorded ones.
        (3..14).for_each(|i| write_step(&obs, i));
        let cfg_path = tmp.path().join("serve.toml");
        std::fs::write(&cfg_path, &config).unwrap();
        let out_path = tmp.path().join("calibrated.toml");
        let target = 0.3;
        let report: Value = serde_json::from_str(&ok(run(&[
            "calibrate",
            "--config",
            s(&cfg_path),
            "--model",
            "demo",
            "--observations",
            s(&obs),
            "--target-rate",
            "0.3",
            "--out",
            s(&out_path),
            "--json",
            "--verify",
        ])))
        .unwrap();
        let gamma = report["gamma"].as_f64().unwrap();
        let calibrated = std::fs::read_to_string(&out_path).unwrap();
        assert!(
            calibrated.contains("# calibration test config") && calibrated.contains("# the tiny model") && calibrated.contains("alpha = 0.07"),
            "{calibrated}"
        );

        // The server reads the new γ and its entropies fire at the calibrated rate.
        let server = Server::with_config(&calibrated).ready().await;
        let client = reqwest::Client::new();
        let info: Value = client.get(format!("{}/v1/models/demo", server.rest)).send().await.unwrap().json().await.unwrap();
        assert_eq!(info["info"]["default_uaor"]["gamma"].as_f64().unwrap() as f32, gamma as f32, "{info}");
        let num_layers = info["info"]["num_layers"].as_u64().unwrap() as usize;
        let (mut above, mut decisions) = (0, 0);
        for body in bodies(&obs) {
            let (status, v) = post(&client, &format!("{}/v1/predict", server.rest), &body).await;
            assert_eq!(status, 200, "{v}");
            // Layers 0 ..= L-2 decide (the default window; the last has no next layer).
            for l in v["trace"]["layers"].as_array().unwrap().iter().filter(|l| (l["layer"].as_u64().unwrap() as usize) + 1 < num_layers) {
                decisions += 1;
                above += usize::from(l["entropy"].as_f64().unwrap() as f32 > gamma as f32);
            }
        }
        assert_eq!(decisions, 14 * (num_layers - 1));
        let rate = above as f64 / decisions as f64;
        assert!((rate - target).abs() <= 1.0 / num_layers as f64, "rate {rate} at γ {gamma}, target {target}, {num_layers} layers");
        assert!((rate - report["rate"].as_f64().unwrap()).abs() < 1e-9, "server rate {rate} vs calibrate's {}", report["rate"]);
        assert_eq!(report["decisions"].as_u64().unwrap() as usize, decisions);

        // `--verify`'s live rate is what the server does with the calibrated config's defaults.
        let mut fired = 0;
        for mut body in bodies(&obs) {
            body.as_object_mut().unwrap().remove("uaor");
            let (status, v) = post(&client, &format!("{}/v1/predict", server.rest), &body).await;
            assert_eq!(status, 200, "{v}");
            fired += v["trace"]["layers"].as_array().unwrap().iter().filter(|l| l["injected"] == true).count();
        }
        assert!(fired > 0);
        assert!((fired as f64 / decisions as f64 - report["live_rate"].as_f64().unwrap()).abs() < 1e-9, "{fired} fired vs {}", report["live_rate"]);

        // `trace --config` draws the calibrated γ and marks the same share of deciding points.
        let cal_path = tmp.path().join("calibrated.toml");
        let plot = tmp.path().join("calibrated.svg");
        ok(run(&["trace", "--config", s(&cal_path), "--model", "demo", "--observations", s(&obs), "--plot", s(&plot)]));
        let (series, points, drawn_gamma) = svg_points(&plot);
        assert_eq!((series, drawn_gamma as f32), (14, gamma as f32));
        let marked = points.iter().filter(|p| p.2).count();
        assert_eq!(marked, above, "the plot marks the decisions above γ");
    })
    .await
}

#[test]
fn calibrate_prints_the_distribution() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, config) = setup(tmp.path());
    let obs = tmp.path().join("obs");
    (0..6).for_each(|i| write_step(&obs, i));
    let cfg_path = tmp.path().join("serve.toml");
    std::fs::write(&cfg_path, &config).unwrap();
    let text = ok(run(&["calibrate", "--config", s(&cfg_path), "--model", "demo", "--observations", s(&obs), "--target-rate", "0.5"]));
    for needle in ["p50", "window", "early", "entropy histogram", "proposed gamma", "(target 50.0%)", "serve.calibrated.toml"] {
        assert!(text.contains(needle), "`{needle}` missing from:\n{text}");
    }
    assert!(tmp.path().join("serve.calibrated.toml").is_file());
    // An unknown model is named.
    let out = run(&["calibrate", "--config", s(&cfg_path), "--model", "nope", "--observations", s(&obs)]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("no model `nope`"));
}

fn svg_points(path: &Path) -> (usize, Vec<(u64, f64, bool)>, f64) {
    let text = std::fs::read_to_string(path).unwrap();
    let doc = roxmltree::Document::parse(&text).expect("valid SVG/XML");
    assert_eq!(doc.root_element().tag_name().name(), "svg");
    let has = |n: &roxmltree::Node, c: &str| n.attribute("class").is_some_and(|v| v.split(' ').any(|x| x == c));
    let points: Vec<_> = doc
        .descendants()
        .filter(|n| n.has_tag_name("circle") && has(n, "point"))
        .map(|n| (n.attribute("data-layer").unwrap().parse().unwrap(), n.attribute("data-entropy").unwrap().parse().unwrap(), has(&n, "triggered")))
        .collect();
    let gamma = doc.descendants().find(|n| n.has_tag_name("line") && has(n, "gamma")).expect("a γ line");
    let series = doc.descendants().filter(|n| n.has_tag_name("polyline")).count();
    (series, points, gamma.attribute("data-gamma").unwrap().parse().unwrap())
}

#[test]
fn trace_plot_has_every_point_and_the_gamma_line() {
    let tmp = tempfile::tempdir().unwrap();
    let (ckpt, _) = setup(tmp.path());
    let obs = tmp.path().join("obs");
    (0..5).for_each(|i| write_step(&obs, i));
    // Layers traced per forward, from the predict contract.
    let step = obs.join("000000");
    let p: Vec<String> = proprio(0.0).iter().map(f32::to_string).collect();
    let (primary, wrist, p) = (step.join("primary.png"), step.join("wrist.png"), p.join(","));
    let one = ["--checkpoint", s(&ckpt), "--instruction", INSTRUCTIONS[0], "--image", s(&primary), "--image", s(&wrist), "--proprio", &p];
    let pred: Value = serde_json::from_str(&ok(run(&[&["predict", "--json", "--trace", "--trigger", "none"][..], &one[..]].concat()))).unwrap();
    let layers = pred["trace"]["layers"].as_array().unwrap().iter().filter(|l| l["entropy"].is_number()).count();
    assert!(layers >= 3);

    let plot = tmp.path().join("many.svg");
    ok(run(&["trace", "--checkpoint", s(&ckpt), "--observations", s(&obs), "--plot", s(&plot), "--gamma", "0.3"]));
    let (series, points, gamma) = svg_points(&plot);
    assert_eq!((series, points.len(), gamma), (5, 5 * layers, 0.3));
    let last = points.iter().map(|p| p.0).max().unwrap();
    for (layer, u, triggered) in &points {
        assert_eq!(*triggered, *u as f32 > 0.3 && *layer < last, "layer {layer} entropy {u}");
    }

    let single = tmp.path().join("one.svg");
    ok(run(&[&["trace", "--plot", s(&single)][..], &one[..]].concat()));
    let (series, points, gamma) = svg_points(&single);
    assert_eq!((series, points.len(), gamma), (1, layers, 0.8), "the default γ is the spec's 0.8");
    let first: Vec<f64> = pred["trace"]["layers"].as_array().unwrap().iter().filter_map(|l| l["entropy"].as_f64()).collect();
    let drawn: Vec<f64> = points.iter().map(|p| p.1).collect();
    assert_eq!(drawn.iter().map(|u| *u as f32).collect::<Vec<_>>(), first.iter().map(|u| *u as f32).collect::<Vec<_>>(), "the plot draws predict's entropies");
}

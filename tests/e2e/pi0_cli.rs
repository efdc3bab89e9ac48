//! The offline `vla-serve predict` contract for π0, through the real binary on the committed
//! official-layout fixture (`tools/reference/pi0_fixtures.py`): `--noise` (float32 [50, 32])
//! and `--seed` reproduce the PyTorch reference's chunk, `--steps` and UaOR flags reach the
//! policy, a missing camera is masked, and `synth pi0` output loads through the same path.

use std::path::PathBuf;
use std::process::{Command, Output};

use serde_json::Value;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_vla-serve")
}

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/pi0")
}

fn expected() -> Value {
    serde_json::from_str(&std::fs::read_to_string(fixtures().join("expected.json")).unwrap()).unwrap()
}

fn run(args: &[String]) -> Output {
    Command::new(bin()).args(args).output().expect("run vla-serve")
}

/// `predict` on fixture observation `i` with `extra` flags.
fn predict(i: usize, extra: &[&str]) -> Output {
    let exp = expected();
    let o = &exp["observations"][i];
    let f = fixtures();
    let mut args: Vec<String> = vec!["predict".into(), "--checkpoint".into(), f.join("tiny").display().to_string()];
    for img in o["images"].as_array().unwrap() {
        args.extend(["--image".into(), f.join(img.as_str().unwrap()).display().to_string()]);
    }
    let state: Vec<String> = o["state"].as_array().unwrap().iter().map(|v| v.to_string()).collect();
    args.extend(["--instruction".into(), o["instruction"].as_str().unwrap().into(), "--proprio".into(), state.join(","), "--json".into()]);
    args.extend(extra.iter().map(|s| s.replace("{noise}", &f.join(format!("obs{i}_noise.npy")).display().to_string())));
    run(&args)
}

fn json_of(out: &Output) -> Value {
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("stdout is one JSON object")
}

fn case(i: usize, name: &str) -> Value {
    expected()["observations"][i]["cases"].as_array().unwrap().iter().find(|c| c["name"] == name).unwrap().clone()
}

fn max_rel(a: &Value, b: &Value) -> f64 {
    let flat = |v: &Value| -> Vec<f64> { v.as_array().unwrap().iter().flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap())).collect() };
    let (a, b) = (flat(a), flat(b));
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f64, |m, v| m.max(v.abs()));
    a.iter().zip(&b).fold(0f64, |m, (x, y)| m.max((x - y).abs())) / scale
}

#[test]
fn noise_file_reproduces_the_reference_chunk_with_a_masked_camera() {
    // Observation 0 has two of the three cameras: the right wrist is masked.
    let off = json_of(&predict(0, &["--noise", "{noise}", "--uaor", "off"]));
    assert_eq!(off.as_object().unwrap().keys().collect::<Vec<_>>(), vec!["actions"], "no trace without --trace");
    let actions = off["actions"].as_array().unwrap();
    assert_eq!(actions.len(), 50);
    assert!(actions.iter().all(|r| r.as_array().unwrap().len() == 7), "output_action_dim columns");
    let err = max_rel(&off["actions"], &case(0, "off")["actions"]);
    assert!(err < 1e-4, "off: rel err {err:e}");
    let five = json_of(&predict(0, &["--noise", "{noise}", "--uaor", "off", "--steps", "5"]));
    assert!(max_rel(&five["actions"], &case(0, "steps5")["actions"]) < 1e-4);
    assert!(max_rel(&five["actions"], &off["actions"]) > 1e-3, "--steps had no effect");
}

#[test]
fn seed_and_uaor_flags_reproduce_the_reference() {
    let seeded = json_of(&predict(1, &["--seed", "7", "--uaor", "off"]));
    assert!(max_rel(&seeded["actions"], &case(1, "seed7")["actions"]) < 1e-4);
    let want = case(1, "entropy_partial");
    let gamma = want["uaor"]["gamma"].as_f64().unwrap().to_string();
    let on = json_of(&predict(1, &["--noise", "{noise}", "--gamma", &gamma, "--alpha", "0.05", "--trigger", "entropy", "--trace"]));
    assert!(max_rel(&on["actions"], &want["actions"]) < 1e-4);
    let layers = on["trace"]["layers"].as_array().unwrap();
    assert_eq!(layers.len(), 4);
    for (i, l) in layers.iter().enumerate() {
        assert_eq!(l["injected"], want["injected"][i], "layer {i}");
        if let Some(e) = l["entropy"].as_f64() {
            assert!((e - want["entropy"][i].as_f64().unwrap()).abs() < 1e-4, "layer {i} entropy");
        }
    }
}

#[test]
fn wrong_noise_and_camera_counts_fail_naming_the_problem() {
    let dir = std::env::temp_dir().join(format!("vla-pi0-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // A CogACT-shaped [16, 7] noise file is not π0's [50, 32].
    let bad = dir.join("noise.npy");
    candle_core::Tensor::zeros((16, 7), candle_core::DType::F32, &candle_core::Device::Cpu).unwrap().write_npy(&bad).unwrap();
    let out = predict(0, &["--noise", bad.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--noise") && err.contains("[50, 32]"), "{err}");
    let img = fixtures().join("obs1_cam0.png").display().to_string();
    let ckpt = fixtures().join("tiny").display().to_string();
    let mut args: Vec<String> = ["predict", "--checkpoint", &ckpt, "--instruction", "x", "--proprio", "0,0,0,0,0,0,0,0", "--json"].map(String::from).to_vec();
    for _ in 0..4 {
        args.extend(["--image".into(), img.clone()]);
    }
    let out = run(&args);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("images"), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn a_synthesized_checkpoint_serves_the_contract() {
    let dir = std::env::temp_dir().join(format!("vla-pi0-synth-{}", std::process::id()));
    let out = run(&["synth", "pi0", "--size", "tiny", "--out", dir.to_str().unwrap()].map(String::from));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let img = fixtures().join("obs1_cam0.png").display().to_string();
    let ckpt = dir.display().to_string();
    let args = ["predict", "--checkpoint", &ckpt, "--image", &img, "--instruction", "open the drawer", "--proprio", "0,0,0,0,0,0,0,0", "--seed", "1", "--json"];
    let a = json_of(&run(&args.map(String::from)));
    let b = json_of(&run(&args.map(String::from)));
    assert_eq!(a, b, "the same seed gives the same chunk");
    assert_eq!(a["actions"].as_array().unwrap().len(), 50);
    assert!(a["actions"][0].as_array().unwrap().len() == 7);
}

//! The offline `vla-serve predict` contract, driven through the real binary on the
//! official-layout fixture checkpoint and on a freshly synthesized one.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::max_rel;
use serde_json::Value;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_vla-serve")
}

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/openvla-oft")
}

fn run(args: &[&str]) -> Output {
    Command::new(bin()).args(args).output().expect("run vla-serve")
}

fn predict(extra: &[&str]) -> Output {
    predict_cmd(extra).output().expect("run vla-serve")
}

/// The contract's `predict` invocation on the fixture checkpoint, plus `extra`.
fn predict_cmd(extra: &[&str]) -> Command {
    let tiny = fixtures().join("tiny");
    let p = fixtures().join("obs0_primary.png");
    let w = fixtures().join("obs0_wrist.png");
    let mut args = vec![
        "predict",
        "--checkpoint",
        tiny.to_str().unwrap(),
        "--instruction",
        "Pick up the black bowl between the plate and the ramekin and place it on the plate",
        "--image",
        p.to_str().unwrap(),
        "--image",
        w.to_str().unwrap(),
        "--proprio",
        "-0.052,0.241,1.187,3.121,-0.094,-0.083,0.0412,-0.0389",
        "--json",
        "--no-center-crop",
    ];
    args.extend_from_slice(extra);
    let mut cmd = Command::new(bin());
    cmd.args(&args);
    cmd
}

fn json_of(out: &Output) -> Value {
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("stdout is one JSON object")
}

/// `s` without terminal colour codes (`ESC [ … m`), which the log's fields carry.
fn strip_ansi(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.chars();
    while let Some(c) = chars.next() {
        if c == '\x1b' {
            chars.by_ref().take_while(|&c| c != 'm').for_each(drop);
        } else {
            out.push(c);
        }
    }
    out
}

fn expected_case(name: &str) -> Value {
    let exp: Value = serde_json::from_str(&std::fs::read_to_string(fixtures().join("expected.json")).unwrap()).unwrap();
    exp["observations"][0]["cases"].as_array().unwrap().iter().find(|c| c["name"] == name).unwrap().clone()
}

#[test]
fn contract_json_matches_the_reference_with_uaor_off_and_on() {
    let off = json_of(&predict(&["--uaor", "off"]));
    assert_eq!(off.as_object().unwrap().keys().collect::<Vec<_>>(), vec!["actions"], "no trace without --trace");
    let actions = off["actions"].as_array().unwrap();
    assert_eq!(actions.len(), 8);
    assert!(actions.iter().all(|r| r.as_array().unwrap().len() == 7));
    assert!(max_rel(&off["actions"], &expected_case("off")["actions"]) < 1e-4);

    let on = json_of(&predict(&["--gamma", "0.5", "--alpha", "0.05", "--trigger", "entropy", "--trace"]));
    let want = expected_case("entropy_g050_a005");
    assert!(max_rel(&on["actions"], &want["actions"]) < 1e-4);
    let layers = on["trace"]["layers"].as_array().unwrap();
    assert_eq!(layers.len(), 4);
    for (i, l) in layers.iter().enumerate() {
        assert_eq!(l["layer"], i);
        assert_eq!(l["injected"], want["injected"][i]);
        assert!((l["entropy"].as_f64().unwrap() - want["entropy"][i].as_f64().unwrap()).abs() < 1e-4);
    }
}

/// The CPU kernels are exact speed-ups: with the weights in panels (the default), only the LM
/// head in panels, or none (candle's GEMM), the same request's actions, entropies and
/// injection decisions agree to f32 rounding.
#[test]
fn the_cpu_kernels_give_the_same_answer_to_rounding() {
    let args = ["--gamma", "0.5", "--alpha", "0.05", "--trigger", "entropy", "--trace"];
    let with = |panels: &str| {
        let mut cmd = predict_cmd(&args);
        cmd.env("VLA_SERVE_PANELS", panels).env("RUST_LOG", "vla_serve=debug").env_remove("VLA_SERVE_BLAS");
        let out = cmd.output().expect("run vla-serve");
        let want = match panels {
            "off" => "candle",
            "head" => "panels-head",
            _ => "panels",
        };
        let log = strip_ansi(&String::from_utf8_lossy(&out.stderr));
        // Not where the CPU lacks AVX2 + FMA: there every setting runs candle's GEMM.
        if vla_models::nn::panels::PanelWeight::supported() {
            assert!(log.contains(&format!("cpu_f32_kernel={want}")), "VLA_SERVE_PANELS={panels}: {log}");
        }
        json_of(&out)
    };
    let plain = with("off");
    for panels in ["head", "on"] {
        let got = with(panels);
        assert!(max_rel(&got["actions"], &plain["actions"]) < 1e-5, "VLA_SERVE_PANELS={panels}");
        for (g, p) in got["trace"]["layers"].as_array().unwrap().iter().zip(plain["trace"]["layers"].as_array().unwrap()) {
            assert_eq!(g["injected"], p["injected"], "VLA_SERVE_PANELS={panels}");
            assert!((g["entropy"].as_f64().unwrap() - p["entropy"].as_f64().unwrap()).abs() < 1e-5);
        }
    }
}

#[test]
fn bad_invocations_fail_with_a_message_naming_the_problem() {
    // The image count is a runtime setting (1 to 3 cameras): none, or four, is an error.
    let tiny = fixtures().join("tiny");
    let img = fixtures().join("obs0_primary.png");
    let (tiny, img) = (tiny.to_str().unwrap(), img.to_str().unwrap());
    let none = run(&["predict", "--checkpoint", tiny, "--instruction", "x", "--proprio", "0,0,0,0,0,0,0,0", "--json"]);
    let four = run(&[
        "predict",
        "--checkpoint",
        tiny,
        "--instruction",
        "x",
        "--image",
        img,
        "--image",
        img,
        "--image",
        img,
        "--image",
        img,
        "--proprio",
        "0,0,0,0,0,0,0,0",
        "--json",
    ]);
    for out in [none, four] {
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("image"), "{err}");
    }
    let gamma = predict(&["--gamma", "1.5"]);
    assert!(!gamma.status.success());
    assert!(String::from_utf8_lossy(&gamma.stderr).contains("gamma"));
    let proprio = predict(&["--proprio", "1,2"]);
    assert!(!proprio.status.success());
}

#[test]
fn synthesized_checkpoint_predicts_in_the_official_layout() {
    let dir = std::env::temp_dir().join(format!("vla-e2e-synth-{}", std::process::id()));
    let out = run(&["synth", "openvla-oft", "--size", "tiny", "--out", dir.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for f in ["config.json", "model.safetensors.index.json", "model-00001-of-00002.safetensors", "dataset_statistics.json", "tokenizer.json"] {
        assert!(Path::new(&dir).join(f).exists(), "missing {f}");
    }
    // A 256x256 image is resized to 224, the centre crop is on by default.
    let big = dir.join("big.png");
    image::RgbImage::from_fn(256, 256, |x, y| image::Rgb([x as u8, y as u8, 128])).save(&big).unwrap();
    let b = big.to_str().unwrap();
    let args = [
        "predict",
        "--checkpoint",
        dir.to_str().unwrap(),
        "--instruction",
        "open the drawer",
        "--image",
        b,
        "--image",
        b,
        "--proprio",
        "0,0,0,0,0,0,0,0",
        "--trace",
        "--json",
    ];
    let first = json_of(&run(&args));
    let again = json_of(&run(&args));
    assert_eq!(first, again, "predict is deterministic");
    assert!(first["actions"].as_array().unwrap().iter().flat_map(|r| r.as_array().unwrap()).all(|v| v.as_f64().unwrap().is_finite()));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn cogact_reproduces_a_chunk_from_its_initial_noise() {
    let f = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/cogact");
    let exp: Value = serde_json::from_str(&std::fs::read_to_string(f.join("expected.json")).unwrap()).unwrap();
    let o = &exp["observations"][0];
    let off = o["cases"].as_array().unwrap().iter().find(|c| c["name"] == "off").unwrap();
    let (tiny, img, noise) = (f.join("tiny"), f.join("obs0.png"), f.join("obs0_noise.npy"));
    let out = json_of(&run(&[
        "predict",
        "--checkpoint",
        tiny.to_str().unwrap(),
        "--instruction",
        o["instruction"].as_str().unwrap(),
        "--image",
        img.to_str().unwrap(),
        "--noise",
        noise.to_str().unwrap(),
        "--uaor",
        "off",
        "--json",
    ]));
    assert_eq!(out["actions"].as_array().unwrap().len(), 16);
    assert!(max_rel(&out["actions"], &off["actions"]) < 1e-4);
    // A wrong-shaped noise file is refused with its shape named.
    let bad = run(&[
        "predict",
        "--checkpoint",
        tiny.to_str().unwrap(),
        "--instruction",
        "x",
        "--image",
        img.to_str().unwrap(),
        "--noise",
        f.join("../openvla-oft/expected.safetensors").to_str().unwrap(),
        "--json",
    ]);
    assert!(!bad.status.success());
}

#[test]
fn cogact_convert_writes_mmapable_shards_that_answer_identically() {
    let f = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/cogact");
    let scratch = tempfile::tempdir().unwrap();
    let dir = scratch.path().join("CogACT-tiny");
    std::fs::create_dir_all(dir.join("checkpoints")).unwrap();
    for name in ["config.json", "dataset_statistics.json", "tokenizer.json", "tokenizer_config.json", "special_tokens_map.json", "checkpoints/CogACT-tiny.pt"] {
        std::fs::copy(f.join("tiny").join(name), dir.join(name)).unwrap();
    }
    let (img, noise) = (f.join("obs0.png"), f.join("obs0_noise.npy"));
    let predict = |extra: &[&str]| {
        let mut args = vec![
            "predict",
            "--checkpoint",
            dir.to_str().unwrap(),
            "--instruction",
            "Pick coke can",
            "--image",
            img.to_str().unwrap(),
            "--noise",
            noise.to_str().unwrap(),
            "--gamma",
            "0.6",
            "--alpha",
            "0.05",
            "--trace",
            "--json",
        ];
        args.extend_from_slice(extra);
        json_of(&run(&args))
    };
    let from_pt = predict(&[]);
    check_dit_size_flag(&dir, &img);

    let out = run(&["convert", "--checkpoint", dir.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let shards: Vec<String> = String::from_utf8_lossy(&out.stdout).lines().map(str::to_string).collect();
    assert!(!shards.is_empty() && shards.iter().all(|s| s.ends_with(".safetensors") && Path::new(s).is_file()), "{shards:?}");
    assert!(dir.join("model.safetensors.index.json").is_file());
    // With the .pt gone, the converted form alone answers bit for bit as the .pt did.
    std::fs::remove_file(dir.join("checkpoints/CogACT-tiny.pt")).unwrap();
    assert_eq!(predict(&[]), from_pt);
}

/// Without size fields and name in `config.json` the DiT size must come from the flag; a named
/// size is then checked against the tensors.
fn check_dit_size_flag(dir: &Path, img: &Path) {
    let bare = dir.with_file_name("CogACT-unnamed");
    std::fs::create_dir_all(bare.join("checkpoints")).unwrap();
    for name in ["dataset_statistics.json", "tokenizer.json", "tokenizer_config.json", "special_tokens_map.json", "checkpoints/CogACT-tiny.pt"] {
        std::fs::copy(dir.join(name), bare.join(name)).unwrap();
    }
    let mut cfg: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    {
        let section = cfg.as_object_mut().unwrap();
        section.remove("action_model_type");
        section.remove("action_model_args");
    }
    if let Some(vla) = cfg.get_mut("vla").and_then(|v| v.as_object_mut()) {
        vla.remove("action_model_type");
    }
    std::fs::write(bare.join("config.json"), cfg.to_string()).unwrap();
    let stderr = |extra: &[&str]| {
        let mut args = vec!["predict", "--checkpoint", bare.to_str().unwrap(), "--instruction", "x", "--image", img.to_str().unwrap()];
        args.extend_from_slice(extra);
        let out = run(&args);
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let unnamed = stderr(&[]);
    assert!(unnamed.contains("action_model_type"), "{unnamed}");
    let named = stderr(&["--action-model-type", "DiT-S"]);
    assert!(!named.contains("set action_model_type") && named.contains("action_model"), "the flag is used: {named}");
}

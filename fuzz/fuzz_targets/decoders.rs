//! One fuzz target for every request decoder: the first byte picks the front end, the rest
//! is its input. A decoder may refuse anything, but must never panic, hang or allocate
//! without bound; whatever it accepts must be a well-formed observation.
#![no_main]
#![allow(dead_code, unused_imports)]

use vla_serve::api::{act, rest};
use vla_serve::request;
use libfuzzer_sys::fuzz_target;
use vla_models::policies::PolicyInfo;

/// The demo's metadata: two cameras, 8 proprio values, 8×7 actions, default UaOR. From
/// JSON, so fields added later with serde defaults need no change here.
fn info() -> PolicyInfo {
    let v = serde_json::json!({
        "family": "openvla-oft", "cameras": ["primary", "wrist"], "image_size": 224, "proprio_dim": 8,
        "action_dim": 7, "horizon": 8, "num_layers": 4, "default_uaor": uaor::Params::default(),
        "action_low": vec![-1.0f64; 7], "action_high": vec![1.0f64; 7],
    });
    serde_json::from_value(v).expect("the demo's PolicyInfo")
}

/// Whatever decoding accepted is shaped as the model expects.
fn check_accepted(input: request::RequestInput, info: &PolicyInfo) {
    if let Ok((obs, _opts)) = request::decode(input, info) {
        assert_eq!(obs.images.len(), info.cameras.len());
        for im in &obs.images {
            assert_eq!(im.data.len(), im.width * im.height * 3);
        }
        assert!(obs.proprio.as_ref().is_none_or(|p| p.len() == 8 && p.iter().all(|v| v.is_finite())));
        assert!(!obs.instruction.trim().is_empty() && obs.instruction.len() <= request::MAX_INSTRUCTION_BYTES);
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&which, rest)) = data.split_first() else { return };
    let info = info();
    match which % 4 {
        // REST `/v1/predict` JSON.
        0 => {
            if let Ok((_, input)) = rest::decode_predict_body(rest) {
                check_accepted(input, &info);
            }
        }
        // `/act` json-numpy payload.
        1 => {
            if let Ok(serde_json::Value::Object(obs)) = serde_json::from_slice(rest) {
                if let Ok(input) = act::act_input(&obs) {
                    check_accepted(input, &info);
                }
            }
        }
        // One json-numpy array.
        2 => {
            if let Ok(v) = serde_json::from_slice::<serde_json::Value>(rest) {
                if let Ok(a) = act::numpy(&v, "x") {
                    let n: Option<usize> = a.shape.iter().try_fold(1usize, |acc, d| acc.checked_mul(*d));
                    assert!(n.is_some());
                }
            }
        }
        // Encoded image bytes (PNG / JPEG / guessed), and raw pixels with a header.
        _ => {
            let encoded = request::ImageInput::Encoded { format: None, data: rest.to_vec() };
            if let Ok(im) = request::decode_image(&encoded, "images[0]") {
                assert_eq!(im.data.len(), im.width * im.height * 3);
            }
            if rest.len() >= 6 {
                let (h, w, c) = (u16::from_le_bytes([rest[0], rest[1]]) as usize, u16::from_le_bytes([rest[2], rest[3]]) as usize, rest[4] as usize);
                let raw = request::ImageInput::Raw { data: rest[5..].to_vec(), height: h, width: w, channels: c };
                if let Ok(im) = request::decode_image(&raw, "images[0]") {
                    assert_eq!((im.width, im.height, im.data.len()), (w, h, w * h * 3));
                }
            }
        }
    }
});

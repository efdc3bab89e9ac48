//! Parameter validation and the serde shape clients and configs use.

use uaor::{Extractor, Location, Params, Phi, Trigger};

fn field_of(p: Params) -> String {
    match p.validate() {
        Err(uaor::Error::InvalidParam { field, .. }) => field.to_string(),
        other => panic!("expected an invalid-parameter error, got {other:?}"),
    }
}

#[test]
fn invalid_values_name_their_field() {
    assert_eq!(field_of(Params { gamma: 1.5, ..Params::default() }), "gamma");
    assert_eq!(field_of(Params { gamma: f32::NAN, ..Params::default() }), "gamma");
    assert_eq!(field_of(Params { alpha: -0.1, ..Params::default() }), "alpha");
    assert_eq!(field_of(Params { top_k: 0, ..Params::default() }), "top_k");
    assert_eq!(field_of(Params { window: Some([3, 1]), ..Params::default() }), "window");
    let random = Params { trigger: Trigger::Random { rate: 2.0, seed: 0 }, ..Params::default() };
    assert_eq!(field_of(random), "trigger.random.rate");
    assert!(Params::default().validate().is_ok());
    assert!(Params { gamma: 0.0, alpha: 1.0, ..Params::default() }.validate().is_ok());
}

#[test]
fn json_shape_with_defaults_and_unknown_fields_rejected() {
    let p: Params = serde_json::from_str(
        r#"{"gamma": 0.75, "trigger": {"random": {"rate": 0.2, "seed": 3}}, "phi": "silu",
            "extractor": "mean_pool", "location": "next_attn", "window": [2, 5]}"#,
    )
    .unwrap();
    assert_eq!(p.gamma, 0.75);
    assert_eq!(p.alpha, 0.05);
    assert_eq!(p.top_k, 256);
    assert_eq!(p.trigger, Trigger::Random { rate: 0.2, seed: 3 });
    assert_eq!((p.phi, p.extractor, p.location), (Phi::Silu, Extractor::MeanPool, Location::NextAttn));
    assert_eq!(p.window, Some([2, 5]));
    let t: Params = serde_json::from_str(r#"{"trigger": "all"}"#).unwrap();
    assert_eq!(t.trigger, Trigger::All);
    assert!(serde_json::from_str::<Params>(r#"{"gama": 0.5}"#).is_err());
    assert!(serde_json::from_str::<Params>(r#"{"trigger": "sometimes"}"#).is_err());
}

//! Fault injection for the end-to-end fault tests; compiled only with the `fault-injection`
//! feature, never into a release build. A sample whose first proprio value is
//! [`PANIC_PROPRIO`] makes the model thread panic inside `predict`, exactly where a model bug
//! would, so the tests exercise the real `catch_unwind` path (a proprio sentinel, unlike the
//! instruction, lets a poisoned sample share a batch with good ones).

use vla_models::policies::{Observation, PredictOptions};

pub const PANIC_PROPRIO: f32 = -12345.0;

/// Called by the engine right before `Policy::predict`, inside its `catch_unwind`.
pub fn before_predict(inputs: &[(Observation, PredictOptions)]) {
    if inputs.iter().any(|(obs, _)| obs.proprio.as_ref().and_then(|p| p.first()) == Some(&PANIC_PROPRIO)) {
        panic!("injected fault: a model panicked inside predict");
    }
}

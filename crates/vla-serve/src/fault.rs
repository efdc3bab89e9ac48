//! Fault injection for the end-to-end fault tests; compiled only with the `fault-injection`
//! feature, never into a release build. A request whose instruction starts with
//! [`PANIC_INSTRUCTION`] makes the model thread panic inside `predict`, exactly where a model
//! bug would, so the test exercises the real `catch_unwind` path.

use vla_models::policies::{Observation, PredictOptions};

pub const PANIC_INSTRUCTION: &str = "vla-fault: panic";

/// Called by the engine right before `Policy::predict`, inside its `catch_unwind`.
pub fn before_predict(inputs: &[(Observation, PredictOptions)]) {
    if inputs.iter().any(|(obs, _)| obs.instruction.starts_with(PANIC_INSTRUCTION)) {
        panic!("injected fault: a model panicked inside predict");
    }
}

//! Loading a policy from a checkpoint by its `config.json`'s family: `vla_models::policies::load`,
//! under the names the rest of the server uses.

use vla_models::policies::Policy;

pub use vla_models::policies::LoadChoices;

pub fn load_policy(spec: &str, choices: &LoadChoices) -> anyhow::Result<Box<dyn Policy>> {
    let policy = vla_models::policies::load(spec, choices)?;
    tracing::debug!(dtype = ?choices.dtype, cpu_f32_kernel = %vla_models::nn::f32_kernel(), "policy loaded");
    Ok(policy)
}
